"""The README's code example runs as written, and its commands are the ones CI runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_composition_example_runs():
    section = README.split("## Compose the parts in your own pipeline", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - our own documentation
    assert namespace["out"]["grad_cosine"].numel() == 1


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "<!-- test-command -->" in ci
    command = re.search(r"<!-- test-command -->\n```bash\n(.*?)\n```", README, re.S).group(1)
    assert "pip install torch==2.13.0" in command and "pytest" in command
    assert re.search(
        r"<!-- recipe-command -->\n```bash\n.*python recipes/continual_soc.py\n```", README
    )
