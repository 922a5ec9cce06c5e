"""Continual task schedule: a sequence of (mode, frames), one pass, never revisited.

Paper §4.2 / DESIGN.md §1: tasks arrive one after another, each seen once for a number of
frames, and are never revisited in training. :class:`ContinualSchedule` counts frames and
says which stage (task) is active; :class:`~torchrl_options.envs.HiddenModeTransform`
advances it by one frame per step and ends the episode (``truncated``) at each boundary.
"""

from __future__ import annotations

import bisect
import logging
from collections.abc import Sequence
from typing import Any

logger = logging.getLogger(__name__)

__all__ = ["ContinualSchedule"]


class ContinualSchedule:
    """A one-pass sequence of ``(mode, frames)`` stages driven by frame counts.

    Stage ``i`` is active for frames ``[b_i, b_{i+1})`` with ``b_0 = 0`` and
    ``b_{i+1} = b_i + frames_i``. After the last stage the schedule is :attr:`finished` and
    stays on the last mode.

    Args:
        stages (sequence of (mode, frames)): ``mode`` is a mode name (str) or index (int),
            ``frames`` a positive int.

    Keyword Args:
        allow_revisits (bool): allow a mode to appear in two stages. Defaults to ``False``
            (the continual protocol sees each task once).

    Examples:
        >>> schedule = ContinualSchedule([("cartpole-balance", 100), ("cartpole-swingup", 50)])
        >>> schedule.boundaries
        [100, 150]
        >>> schedule.advance(100)  # the stage changed
        True
        >>> schedule.current_mode, schedule.stage_index
        ('cartpole-swingup', 1)
    """

    def __init__(
        self, stages: Sequence[tuple[str | int, int]], *, allow_revisits: bool = False
    ) -> None:
        stages = [tuple(stage) for stage in stages]
        if not stages:
            raise ValueError("stages must be a non-empty sequence of (mode, frames).")
        for stage in stages:
            if len(stage) != 2:
                raise ValueError(f"Each stage must be (mode, frames), got {stage!r}.")
            mode, frames = stage
            if not isinstance(mode, (str, int)) or isinstance(mode, bool):
                raise ValueError(f"A stage's mode must be a name or an index, got {mode!r}.")
            if isinstance(frames, bool) or not isinstance(frames, int) or frames <= 0:
                raise ValueError(
                    f"frames must be a positive int for every stage, got {frames!r} for mode {mode!r}."
                )
        modes = [mode for mode, _ in stages]
        if not allow_revisits and len(set(modes)) != len(modes):
            raise ValueError(
                f"A continual schedule visits each mode once, got {modes}; pass "
                "allow_revisits=True to repeat modes."
            )
        self.stages: list[tuple[str | int, int]] = stages
        self.allow_revisits = allow_revisits
        self.boundaries: list[int] = []
        total = 0
        for _, frames in stages:
            total += frames
            self.boundaries.append(total)
        self.frames_done = 0
        self._warned_finished = False

    @property
    def total_frames(self) -> int:
        """Frames over all stages."""
        return self.boundaries[-1]

    @property
    def modes(self) -> list[str | int]:
        """The stages' modes, in order."""
        return [mode for mode, _ in self.stages]

    def stage_at(self, frame: int) -> int:
        """Index of the stage active at ``frame`` (the last one once finished)."""
        return min(bisect.bisect_right(self.boundaries, frame), len(self.stages) - 1)

    @property
    def stage_index(self) -> int:
        """Index of the active stage."""
        return self.stage_at(self.frames_done)

    @property
    def current_mode(self) -> str | int:
        """Mode of the active stage."""
        return self.stages[self.stage_index][0]

    @property
    def finished(self) -> bool:
        """``True`` once every stage's frames are done."""
        return self.frames_done >= self.total_frames

    def advance(self, frames: int = 1) -> bool:
        """Counts ``frames`` more frames; returns ``True`` when the active stage changed."""
        if frames < 0:
            raise ValueError(f"frames must be >= 0, got {frames}.")
        before = self.stage_index
        self.frames_done += frames
        # a run of exactly the schedule's frames ends on its last frame: only frames past it
        # (more frames collected than scheduled) are worth a warning
        if self.frames_done > self.total_frames and not self._warned_finished:
            self._warned_finished = True
            logger.warning(
                "ContinualSchedule finished after %d frames; staying on mode %r.",
                self.total_frames,
                self.current_mode,
            )
        return self.stage_index != before

    def resolve(self, mode_names: Sequence[str]) -> ContinualSchedule:
        """Returns a copy whose modes are indices into ``mode_names`` (names checked)."""
        stages = []
        for mode, frames in self.stages:
            if isinstance(mode, str):
                if mode not in mode_names:
                    raise ValueError(
                        f"Schedule mode {mode!r} is not one of the env's modes {list(mode_names)}."
                    )
                mode = list(mode_names).index(mode)
            elif not 0 <= mode < len(mode_names):
                raise ValueError(
                    f"Schedule mode index {mode} out of range for {len(mode_names)} modes."
                )
            stages.append((mode, frames))
        out = ContinualSchedule(stages, allow_revisits=self.allow_revisits)
        out.frames_done = self.frames_done
        return out

    def split(self, num_workers: int) -> ContinualSchedule:
        """Per-worker schedule of a batch of ``num_workers`` envs stepped in lockstep.

        Each stage's frames are divided by ``num_workers`` (they must divide exactly), so
        that the batch as a whole switches at the frame counts of this schedule.
        """
        if num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}.")
        bad = [frames for _, frames in self.stages if frames % num_workers]
        if bad:
            raise ValueError(
                f"Every stage's frames must be divisible by num_workers={num_workers}; got {bad}."
            )
        out = ContinualSchedule(
            [(mode, frames // num_workers) for mode, frames in self.stages],
            allow_revisits=self.allow_revisits,
        )
        out.frames_done = self.frames_done // num_workers
        return out

    def state_dict(self) -> dict[str, Any]:
        """Frames done and the stages (to check a checkpoint matches)."""
        return {"frames_done": self.frames_done, "stages": list(self.stages)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`; raises if the stages differ."""
        if [tuple(s) for s in state["stages"]] != self.stages:
            raise ValueError(
                f"Checkpoint schedule {state['stages']} does not match this schedule {self.stages}."
            )
        self.frames_done = int(state["frames_done"])
        self._warned_finished = self.frames_done > self.total_frames

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(stages={self.stages}, frames_done={self.frames_done}, "
            f"stage_index={self.stage_index})"
        )
