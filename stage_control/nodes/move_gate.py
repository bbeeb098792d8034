"""Which lockstep samples the plant takes commands for: the moves announced and ended.

The controller announces a move on ``move/goal`` and ends it on ``move/result``
(msg_docs/topics.md).  A lockstep plant applies a command only while a move
runs, or up to the last sample of a move that ended (its last command may
still be on its way), or through the band watch after a move ended in
position.  Everything else is an idle command and is ignored.

A move is known by its goal id *and* its start time (``start_time_s``): goal
ids start again at 1 when the controller restarts, and anyone on the domain can
publish a result, so a result that names only a goal id must not close a move
announced later.  The two topics are separate writers and need not arrive in
order; a result that comes before its announcement is remembered (a bounded
number of them), so that the late announcement does not open a move that is
already over.

Pure bookkeeping, no ROS import.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

#: ended moves remembered whose announcement has not arrived (oldest forgotten first)
EARLY_RESULTS_KEPT = 256
#: a goal must start within this many samples of the plant's current one
GOAL_START_WINDOW = 100
#: longest band watch a goal message may ask for (s)
MAX_BAND_WATCH_S = 3600.0


@dataclass(frozen=True)
class _Ended:
    end_sample: int
    succeeded: bool


def _number(value) -> float:
    """``value`` as a float if it is a JSON number, else NaN."""
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan


def _goal_id_problem(payload: dict) -> str:
    goal_id = payload.get("goal_id")
    if isinstance(goal_id, bool) or not isinstance(goal_id, int) or not 1 <= goal_id < 2**31:
        return f"goal_id={str(goal_id)[:40]}: must be an integer in [1, 2147483647]"
    return ""


def _time_problem(payload: dict, field: str) -> str:
    value = _number(payload.get(field))
    if not (math.isfinite(value) and 0.0 <= value <= 4.1e9):
        return f"{field}={str(payload.get(field))[:40]}: must be a finite number of seconds in [0, 4.1e9]"
    return ""


class MoveGate:
    """Moves announced on ``move/goal`` and ended on ``move/result``, in samples of ``sample_time`` s."""

    def __init__(self, sample_time: float) -> None:
        self.sample_time = sample_time
        self._running: dict[tuple[int, int], int] = {}   # (goal id, start sample) -> watch samples
        self._ended_early: OrderedDict[tuple[int, int], _Ended] = OrderedDict()
        self.last_end_sample = -1     # last sample of the last move that ended
        self.watch_end_sample = -1    # last sample of the band watch after a move in position
        self.last_ended = ""          # which move ended last (for the stall report)

    @property
    def running(self) -> bool:
        """A move is announced and has not ended."""
        return bool(self._running)

    def takes_command(self, sample: int) -> bool:
        """A command for ``sample`` belongs to a move (running, ending, or watching the band)."""
        return self.running or sample <= max(self.last_end_sample, self.watch_end_sample)

    def _key(self, payload: dict) -> tuple[int, int]:
        return payload["goal_id"], round(_number(payload["start_time_s"]) / self.sample_time)

    def announced(self, payload: dict, current_sample: int) -> str:
        """Take a ``move/goal`` payload while the plant is at ``current_sample``; returns why it
        is dropped, or an empty string.  A goal starts at the sample the plant waits at when it
        is announced; while a move it preempts runs, the loop may go on for a few samples before
        the announcement arrives, hence the window of ``GOAL_START_WINDOW`` samples."""
        problem = _goal_id_problem(payload) or _time_problem(payload, "start_time_s")
        if problem:
            return problem
        start_sample = round(_number(payload["start_time_s"]) / self.sample_time)
        if abs(start_sample - current_sample) > GOAL_START_WINDOW:
            return (f"start_time_s={payload['start_time_s']!r}: sample {start_sample} is more than "
                    f"{GOAL_START_WINDOW} samples from the plant's sample {current_sample}")
        watch = _number(payload.get("band_watch_s", 0.0))
        if not (math.isfinite(watch) and 0.0 <= watch <= MAX_BAND_WATCH_S):
            return f"band_watch_s={str(payload.get('band_watch_s'))[:40]}: must be in [0, {MAX_BAND_WATCH_S:g}] s"
        key = self._key(payload)
        watch_samples = round(watch / self.sample_time)
        ended = self._ended_early.pop(key, None)
        if ended is not None:     # its result overtook the announcement
            self._close(key, ended, watch_samples)
        else:
            self._running[key] = watch_samples
        return ""

    def ended(self, payload: dict, current_sample: int) -> str:
        """Take a ``move/result`` payload while the plant is at ``current_sample``.

        A result without ``start_time_s`` belongs to a goal that never started (it was
        preempted or canceled before its first sample): there is nothing to close."""
        problem = _goal_id_problem(payload) or _time_problem(payload, "end_time_s")
        if problem:
            return problem
        if "start_time_s" not in payload:
            return ""
        problem = _time_problem(payload, "start_time_s")
        if problem:
            return problem
        key = self._key(payload)
        # never later than now: a forged result cannot open a window for future commands
        end_sample = min(round(_number(payload["end_time_s"]) / self.sample_time), current_sample)
        ended = _Ended(end_sample, payload.get("code") == "SUCCEEDED")
        if key in self._running:
            self._close(key, ended, self._running.pop(key))
        else:
            self._ended_early[key] = ended
            while len(self._ended_early) > EARLY_RESULTS_KEPT:
                self._ended_early.popitem(last=False)
        return ""

    def _close(self, key: tuple[int, int], ended: _Ended, watch_samples: int) -> None:
        self.last_end_sample = max(self.last_end_sample, ended.end_sample)
        if ended.succeeded and watch_samples:
            self.watch_end_sample = max(self.watch_end_sample, ended.end_sample + watch_samples)
        self.last_ended = f"goal {key[0]} (started at sample {key[1]}) ended at sample {ended.end_sample}"
