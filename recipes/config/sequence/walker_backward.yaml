# @package env
# The paper's setting: walker tasks whose hidden reward mode reverses the walking direction.
sequence: walker_backward
tasks: [walker-walk, walker-walk_backward, walker-run, walker-run_backward]
