"""``ropecpd repeat``: repeat a taught task headless on rope shapes it has never seen.

Each trial lays a new rope (``app.scenes.trial_rope``: the training rope bent, turned up to 20
degrees and shifted up to 5 cm, from the trial's seed) in a fresh simulated cell, then loops the
console's own repeat path (``app.teaching.Repeater``): camera cloud -> tracker (never the ground
truth) -> planner (the most similar taught step or recovery, eq. 12) -> its trajectory warped onto
the tracked rope (eqs. 13-14) -> IK and execution in the cell, tracking as it moves. It stops
when the task's last step has run, when the planner asks for a recovery (best similarity below
80 %), when the cell refuses a trajectory, or when the planner picks a recovery move after
``app.teaching.MAX_RECOVERY_MOVES`` of them have run (the rope is not recovering). The trial is
then judged against the task's goal shape (``app.tasks.judge``: shape distance after the paper's
normalisation, and a closed loop for ``loop``).

Every trial is recorded as a session MCAP (``server.session``: clouds, tracked rope, decisions
with their warped waypoints, grasp events, failures; the simulator's rope at the end on tracker
``ground_truth``), under ``recordings/sessions/repeat-<task>-<time>/``, which the console's review
and Foxglove open. A progress bar runs on stderr; ``--json`` prints one JSON object on stdout.

``--inject-failures`` runs ``app.failures``: each trial suffers one failure (the rope slips from
the gripper, or is knocked into a shape no step has); the first failure of each kind is answered
by a scripted recovery demonstration, later ones must be recovered without help.
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from app import tasks
from app.cell import Cell, ImageCell
from app.loop import MAX_RECOVERY_MOVES, GoalCheck, Repeater, RepeatPlan, StepReport, finished, goal_check
from app.scenes import training_rope, trial_rope
from app.sim import SimCell
from app.station import Observation, Station
from app.stream import CellStream
from server.library import Library, Task
from server.session import SessionRecorder
from server.settings import default_recordings_dir

FRAME_TRACKER = "rope"
"""Tracker id of the tracked rope in a trial's session file."""
TRUTH_TRACKER = "ground_truth"
"""Tracker id under which the simulator's own rope is recorded at the end of a trial (review only)."""


# --------------------------------------------------------------------------------------------
# What a trial reports


@dataclass
class StepRecord:
    """One planner decision of a trial and what became of it.

    step / kind: the chosen scenario; eta: its similarity; similarities: {scenario: eta};
    status: 'done', 'needs_recovery', 'failed' (the cell refused or timed out), 'recovered'
    (a recovery was taught for this failure and demonstrated) or 'capped' (a recovery move
    refused after ``MAX_RECOVERY_MOVES`` of them had run); seconds: wall time of the step.
    """

    step: str
    kind: str
    eta: float
    similarities: dict[str, float]
    status: str
    detail: str = ""
    seconds: float = 0.0
    off_course: list[float] | None = None
    """A taught step that ran: how far each node of where it should have left the rope lies
    from the rope tracked after it, metres (``app.loop.StepReport.off_course``)."""
    astray: str = ""
    """Why the step counts as gone astray (``app.loop.astray``; "" when it did not)."""
    ends_off: list[float] | None = None
    """A taught step that ran: how far the rope's ends lie from where it should have left them,
    metres (``app.loop.StepReport.ends_off``)."""
    place_off: dict[str, list[float]] | None = None
    """A taught step that ran: {arm: how far the stretch of rope that arm's gripper held, tracked
    after it, lies from each point where the gripper laid it down, metres}
    (``app.loop.StepReport.place_off``)."""
    disturbed: str = ""
    """Why the rope counts as moved since the decision before left it, with no arm holding it
    (``app.loop.disturbed``; "" when it had not)."""

    @staticmethod
    def of(report: StepReport) -> StepRecord:
        p = report.plan.plan
        off = report.off_course
        return StepRecord(
            step=p.step,
            kind=p.kind,
            eta=p.similarity,
            similarities=dict(p.similarities),
            status=report.status,
            detail=report.detail,
            seconds=report.seconds,
            off_course=None if off is None else [round(float(v), 4) for v in off],
            astray=report.astray.text if report.astray is not None else "",
            ends_off=None if report.ends_off is None else [round(float(v), 4) for v in report.ends_off],
            disturbed=report.disturbed.text if report.disturbed is not None else "",
            place_off=None
            if report.place_off is None
            else {arm: [round(float(v), 4) for v in d] for arm, d in report.place_off.items()},
        )


@dataclass
class TrialResult:
    """One trial: its seed, success and why, the steps it took, its wall time and its recording."""

    index: int
    seed: int
    success: bool
    reason: str
    distance: float | None = None
    loop: bool | None = None
    steps: list[StepRecord] = field(default_factory=list)
    seconds: float = 0.0
    recording: str = ""
    injected: dict[str, Any] | None = None
    tracked: dict[str, Any] | None = None
    """The same judge on the tracked rope after the last decision (what the cell's camera says of
    the result; a real cell has nothing else): {'success', 'detail', 'knot'}, and the loop's goal
    check on it (``app.loop.goal_check``): 'goal_similarity', 'nearest_step',
    'nearest_step_similarity', 'crosses_otherwise', 'goal_reached'."""
    goal_checks: int = 0
    """How many times the last taught step ran and the loop checked the goal (more than one:
    a step's work was found undone there and the run went on)."""


# --------------------------------------------------------------------------------------------
# One trial


class TrialRecorder:
    """The session MCAP of one trial, on the topics and schemas the console streams live
    (``app.stream.CellStream``): every tracked frame with the arms' link frames (and their meshes
    once), the camera's image at each decision, the decisions with their warped waypoints and
    grid, grasp events and failures; the simulator's rope at the end on tracker ``ground_truth``."""

    def __init__(self, path: Path, cell: Cell):
        path.unlink(missing_ok=True)  # a trial run again replaces its recording
        self.session = SessionRecorder(path)
        self.cell = cell
        self.stream = CellStream(self.session, cell, tracker=FRAME_TRACKER)
        self.truth_frames = 0

    def frame(self, obs: Observation, image: bool = False) -> None:
        """A tracked frame, the arms as they stand (and the camera's image, with ``image``)."""
        joints = {arm: self.cell.joints(arm) for arm in self.cell.arms}
        shot = self.cell.last_image() if image and isinstance(self.cell, ImageCell) else None
        self.stream.frame(obs, joints, shot)

    def truth(self, obs: Observation) -> None:
        """The simulator's rope (``obs.nodes``) on tracker ``ground_truth``, for review only."""
        q = obs.quality
        fit = {} if q is None else asdict(q)
        timing = {"update_ms": 0.0, "total_ms": 0.0}
        self.session.frame(TRUTH_TRACKER, self.truth_frames, obs.cloud.points, obs.nodes, fit, timing)
        self.truth_frames += 1

    def decision(self, rp: RepeatPlan) -> None:
        """A decision (the loop's ``on_plan``): the frame it was made on, with the camera's image."""
        self.frame(rp.observation, image=True)
        self.stream.plan(rp)

    def step(self, report: StepReport, library: Library, task: str) -> None:
        """What became of a decision (the loop's ``after_step``): grasps and its failure, if any."""
        self.stream.step(report, library, task)

    def close(self) -> None:
        self.session.close()


@dataclass
class Trial:
    """What one trial works with: the task, its library, the cell and the station on it."""

    spec: tasks.TaskSpec
    library: Library
    cell: SimCell
    station: Station
    out: Path

    @property
    def task(self) -> Task:
        return self.library.task(self.spec.name)


def lay_trial_rope(cell: SimCell, seed: int) -> np.ndarray:
    """Start the cell over with this seed's trial rope; returns its (N, 2) nodes."""
    base = training_rope(cell.config.rope_nodes, cell.config.rope_length)
    xy = trial_rope(base, np.random.default_rng(seed))
    cell.reset(seed, nodes=xy)
    return xy


@dataclass
class TrialHooks:
    """What a run of trials adds to the loop of each trial (``app.failures`` makes the rope slip
    on a frame, knocks it before a decision, and teaches a recovery on a failure): the hooks of
    ``app.loop.Repeater``, each given the trial too. on_failure returns True when a recovery was
    taught and demonstrated there (the trial goes on); on_plan sees each decision."""

    on_frame: Callable[[Trial, Observation], None] | None = None
    before_plan: Callable[[Trial, int], None] | None = None
    on_failure: Callable[[Trial, RepeatPlan, TrialRecorder], bool] | None = None
    on_plan: Callable[[Trial, RepeatPlan], None] | None = None


def run_trial(trial: Trial, index: int, seed: int, hooks: TrialHooks | None = None) -> TrialResult:
    """Run one trial (see the module docstring) through the one task loop and judge it."""
    hooks = hooks or TrialHooks()
    started = time.perf_counter()
    cell, station, spec = trial.cell, trial.station, trial.spec
    lay_trial_rope(cell, seed)
    station.restart_tracking()
    path = trial.out / f"trial-{index:03d}.mcap"
    rec = TrialRecorder(path, cell)
    result = TrialResult(index=index, seed=seed, success=False, reason="", recording=str(path))

    def frame(obs: Observation) -> None:
        rec.frame(obs)
        if hooks.on_frame is not None:
            hooks.on_frame(trial, obs)

    def failure(rp: RepeatPlan) -> bool:
        return hooks.on_failure is not None and hooks.on_failure(trial, rp, rec)

    def before(k: int) -> None:
        if hooks.before_plan is not None:
            hooks.before_plan(trial, k)

    def planned(rp: RepeatPlan) -> None:
        rec.decision(rp)
        if hooks.on_plan is not None:
            hooks.on_plan(trial, rp)

    repeater = Repeater(
        station,
        trial.library,
        on_frame=frame,
        on_plan=planned,
        before_plan=before,
        on_failure=failure,
        after_step=lambda report: rec.step(report, trial.library, spec.name),
    )
    try:
        rec.frame(station.observe())
        reports = repeater.run_task(spec.name)
        result.steps = [StepRecord.of(r) for r in reports]
        steps = trial.task.steps
        done = finished(reports, steps[-1].name, repeater.end)
        if not done:
            result.reason = _why_not(reports, 2 * len(steps) + 2 + MAX_RECOVERY_MOVES, repeater.end)
        truth = cell.ground_truth()
        latest = station.latest
        tracked = station.state() if truth is None or latest is None else latest.nodes
        final = truth if truth is not None else tracked
        if truth is not None and latest is not None:
            rec.truth(Observation(cloud=latest.cloud, nodes=truth, time=latest.time))
        goal = trial.task.goal
        if goal is None:
            raise RuntimeError(f"task {spec.name!r} has no goal shape: teach it again")
        tol = tasks.tolerance(goal, [s.state for s in steps])
        verdict = tasks.judge(spec, goal, final, tol)
        result.distance, result.loop = verdict.distance, verdict.loop
        seen = verdict if truth is None else tasks.judge(spec, goal, tracked, tol)
        end = repeater.end or goal_check(trial.library, spec.name, tracked)
        result.goal_checks = len(repeater.checks)
        result.tracked = {
            "success": bool(done and seen.success),
            "detail": seen.detail,
            "knot": seen.knot,
            "goal_similarity": end.similarity,
            "nearest_step": end.step,
            "nearest_step_similarity": end.step_similarity,
            "crosses_otherwise": end.crosses_otherwise,
            "goal_reached": end.reached,
        }
        if done:
            result.success = verdict.success
            result.reason = verdict.detail if verdict.success else f"goal not reached: {verdict.detail}"
    finally:
        rec.close()
    result.seconds = time.perf_counter() - started
    return result


def _why_not(reports: list[StepReport], limit: int, end: GoalCheck | None = None) -> str:
    """Why a trial's run ended before its last step ran, or with the goal not reached (``end``:
    the run's last goal check)."""
    last = reports[-1] if reports else None
    if last is not None and last.status == "done" and end is not None and end.undone:
        return f"the goal was not reached within {limit} decisions: {end.reason}"
    if last is None or last.status in ("done", "recovered"):
        return f"the last step did not run within {limit} decisions"
    if last.status == "needs_recovery":
        return f"the planner asked for a recovery: {last.plan.plan.reason}"
    if last.status == "capped":
        return last.detail
    return f"{last.step}: {last.detail}"


# --------------------------------------------------------------------------------------------
# Many trials


def open_library(task: str, source: Path) -> tuple[Library, Path]:
    """A working copy of the shipped task library (failures and recoveries of a run go there, not
    into the shipped file); returns it and its folder."""
    path = source / f"{task}.mcap"
    if not path.exists():
        raise FileNotFoundError(f"no task file {path}; teach it first: python -m app.tasks --task {task}")
    work = Path(tempfile.mkdtemp(prefix=f"ropecpd-repeat-{task}-"))
    shutil.copy(path, work / path.name)
    library = Library(work).load()
    if task not in library.tasks:
        raise ValueError(f"{path} does not load as task {task!r}: {library.errors}")
    return library, work


def new_trial(task: str, source: Path | None = None, out: Path | None = None) -> Trial:
    """A cell, a station and a working library for repeating ``task``."""
    spec = tasks.spec(task)
    library, _ = open_library(task, source or default_recordings_dir())
    out = _run_folder(task, out)
    cell = SimCell(seed=0)
    return Trial(spec, library, cell, Station(cell), out)


def _run_folder(task: str, out: Path | None) -> Path:
    """Where a run's trial recordings go (made if missing): ``out``, or a new folder under
    ``recordings/sessions/`` named by the time (``-2``, ``-3``... after it when runs start in
    the same second: two runs never write into one folder)."""
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        return out
    stamp = time.strftime("%Y%m%d-%H%M%S")
    sessions = default_recordings_dir() / "sessions"
    sessions.mkdir(parents=True, exist_ok=True)
    for k in itertools.count(1):
        out = sessions / (f"repeat-{task}-{stamp}" + (f"-{k}" if k > 1 else ""))
        try:
            out.mkdir()
        except FileExistsError:
            continue
        return out
    raise AssertionError("unreachable")


def missed_goal(r: TrialResult) -> bool:
    """The loop's goal check found the goal not reached at least once after the last taught step
    ran (a step's work undone, the run going on; or the run ending with the goal unconfirmed)."""
    reached = bool(r.tracked and r.tracked.get("goal_reached"))
    return r.goal_checks > 1 or (r.goal_checks == 1 and not reached)


def summary(results: list[TrialResult], task: str, seconds: float) -> dict[str, Any]:
    """The JSON report of a run."""
    n = len(results)
    per_step: dict[str, list[float]] = {}
    for r in results:
        for s in r.steps:
            per_step.setdefault(s.step, []).append(s.eta)
    return {
        "task": task,
        "trials": n,
        "successes": sum(r.success for r in results),
        "success_rate": (sum(r.success for r in results) / n) if n else 0.0,
        "seconds_per_trial": {
            "mean": float(np.mean([r.seconds for r in results])) if n else 0.0,
            "max": float(np.max([r.seconds for r in results])) if n else 0.0,
        },
        "similarities": {
            k: {"mean": float(np.mean(v)), "min": float(np.min(v)), "count": len(v)}
            for k, v in per_step.items()
        },
        "failures": [
            {"trial": r.index, "seed": r.seed, "reason": r.reason, "recording": r.recording}
            for r in results
            if not r.success
        ],
        "tracked_verdict": agreement(results),
        "goal_checks": {
            "trials_checked": sum(r.goal_checks > 0 for r in results),
            "not_reached_at_first": sum(missed_goal(r) for r in results),
            "not_reached_at_first_but_succeeded": sum(missed_goal(r) and r.success for r in results),
        },
        "refusals": [
            {"trial": r.index, "seed": r.seed, "step": s.step, "detail": s.detail}
            for r in results
            for s in r.steps
            if s.status == "refused"
        ],
        "per_trial": [
            {
                "trial": r.index,
                "seed": r.seed,
                "success": r.success,
                "reason": r.reason,
                "shape_distance": r.distance,
                "closed_loop": r.loop,
                "seconds": r.seconds,
                "steps": [asdict(s) for s in r.steps],
                "recording": r.recording,
                "tracked_verdict": r.tracked,
                "goal_checks": r.goal_checks,
                **({"injected": r.injected} if r.injected is not None else {}),
            }
            for r in results
        ],
        "seconds": seconds,
    }


def agreement(results: list[TrialResult]) -> dict[str, int]:
    """How the judge on the tracked rope (``TrialResult.tracked``) compares with the judge on the
    simulator's: trials both call a success, the simulator's only, the tracked rope's only,
    neither."""
    pairs = [(r.success, bool(r.tracked and r.tracked["success"])) for r in results]
    return {
        "both": sum(a and b for a, b in pairs),
        "simulator_only": sum(a and not b for a, b in pairs),
        "tracked_only": sum(b and not a for a, b in pairs),
        "neither": sum(not (a or b) for a, b in pairs),
    }


class Campaign(Protocol):
    """What a run of trials adds to each trial and to the run's report (``app.failures``
    injects one failure a trial and counts what the planner made of them)."""

    desc: str

    def hooks(self, index: int) -> TrialHooks:
        """Trial ``index``'s hooks."""
        ...

    def after(self, trial: Trial, index: int, result: TrialResult) -> None:
        """Sees each trial's result (and may add to it)."""
        ...

    def report(self, results: list[TrialResult]) -> dict[str, Any]:
        """What the run's summary gets beside the success rate."""
        ...


def default_jobs() -> int:
    """Worker processes for a run of trials: the cores this process may use."""
    return max(1, len(os.sched_getaffinity(0)))


_worker: Trial | None = None
"""A worker process's own cell, station and working library (``_worker_start``)."""


def _worker_start(task: str, source: Path | None, out: Path) -> None:
    global _worker
    threadpool_limits(1)
    _worker = new_trial(task, source, out)


def _worker_trial(index: int, seed: int) -> TrialResult:
    assert _worker is not None, "the worker was not started"
    return run_trial(_worker, index, seed)


def repeat(
    task: str,
    trials: int,
    seed: int = 0,
    *,
    progress: bool = True,
    source: Path | None = None,
    out: Path | None = None,
    campaign: Campaign | None = None,
    jobs: int | None = None,
) -> dict[str, Any]:
    """Run ``trials`` trials of ``task`` (seeds seed, seed + 1, ...), each through the one task
    loop (``run_trial``) with the ``campaign``'s hooks where given; returns the summary
    (``summary``, plus what the campaign reports).

    ``jobs`` worker processes (default: the machine's cores, ``default_jobs``) each run trials in
    their own cell, one BLAS thread each, as one process does: a trial rebuilds the cell from its
    seed, so its result does not depend on which process ran it or what ran before. A campaign
    runs in one process, in order (a recovery taught in one trial is what later trials use), so
    ``jobs`` is 1 there and more is an error."""
    if jobs is None:
        jobs = 1 if campaign is not None else default_jobs()
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    if campaign is not None and jobs > 1:
        raise ValueError(
            "a run with injected failures runs its trials in order in one process "
            "(a recovery taught in one trial is used by the next): use --jobs 1"
        )
    started = time.perf_counter()
    desc = campaign.desc if campaign is not None else f"repeat {task}"
    bar = tqdm(total=trials, desc=desc, file=sys.stderr, disable=not progress, unit="trial")
    results: list[TrialResult] = []

    def done(r: TrialResult) -> None:
        results.append(r)
        bar.update(1)
        bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")

    jobs = min(jobs, trials)
    try:
        if jobs == 1:
            trial = new_trial(task, source, out)
            out = trial.out
            try:
                with threadpool_limits(1):
                    for i in range(trials):
                        r = run_trial(trial, i, seed + i, None if campaign is None else campaign.hooks(i))
                        if campaign is not None:
                            campaign.after(trial, i, r)
                        done(r)
            finally:
                trial.cell.close()
        else:
            out = _run_folder(task, out)
            pool = ProcessPoolExecutor(
                max_workers=jobs,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_start,
                initargs=(task, source, out),
            )
            try:
                for f in as_completed([pool.submit(_worker_trial, i, seed + i) for i in range(trials)]):
                    done(f.result())
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()
    results.sort(key=lambda r: r.index)
    out_summary = summary(results, task, time.perf_counter() - started)
    out_summary["recordings"] = str(out)
    out_summary["jobs"] = jobs
    if campaign is not None:
        out_summary.update(campaign.report(results))
    return out_summary


def print_summary(s: dict[str, Any]) -> None:
    """The human-readable report of a run, on stdout."""
    t = s["seconds_per_trial"]
    print(
        f"{s['task']}: {s['successes']}/{s['trials']} trials succeeded ({s['success_rate']:.0%}); "
        f"{t['mean']:.1f} s per trial (max {t['max']:.1f} s)"
    )
    for name, v in s["similarities"].items():
        print(f"  similarity at {name:<16} mean {v['mean']:.0%}  min {v['min']:.0%}  ({v['count']} plans)")
    for f in s["failures"]:
        print(f"  trial {f['trial']} (seed {f['seed']}) failed: {f['reason']}")
    v = s["tracked_verdict"]
    print(
        f"  judged on the tracked rope instead of the simulator's: {v['both']} successes on both, "
        f"{v['simulator_only']} on the simulator's only, {v['tracked_only']} on the tracked rope's only"
    )
    g = s["goal_checks"]
    print(
        f"  goal checked after the last step in {g['trials_checked']} trial(s): not reached at first "
        f"in {g['not_reached_at_first']} ({g['not_reached_at_first_but_succeeded']} succeeded in the end)"
    )
    if s["refusals"]:
        print(f"  {len(s['refusals'])} step(s) refused before moving (workspace limits)")
    if "injected" in s:
        c = s["injected"]
        print(
            f"  failures: {c['injected']} injected, {c['flagged']} flagged, {c['retried']} retried, "
            f"{c.get('caught_at_goal', 0)} caught at the goal, "
            f"{c['detected']} detected, {c['missed']} missed ({c.get('absorbed', 0)} of them with the task "
            f"done all the same); {c['recoveries_taught']} recoveries taught; "
            f"{c['recovered_automatically']} of {c['repeats_after_recovery']} repeats recovered by "
            f"their taught recovery, {c.get('recovered_unaided', 0)} with no help at all; "
            f"{c['capped']} stopped at the cap on recovery moves"
        )
    print(f"  recordings: {s.get('recordings', '')}")


def run(args: argparse.Namespace) -> int:
    """``ropecpd repeat``: exit code 0 when every trial ran (whatever its outcome), 2 on bad input."""
    if args.trials < 1:
        print("ropecpd repeat: --trials must be at least 1", file=sys.stderr)
        return 2
    try:
        tasks.spec(args.task)
        campaign = None
        if args.inject_failures:
            from app import failures

            campaign = failures.Injections(args.task)
        s = repeat(args.task, args.trials, args.seed, campaign=campaign, jobs=args.jobs)
    except (ValueError, FileNotFoundError) as exc:
        print(f"ropecpd repeat: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(s))
    else:
        print_summary(s)
    return 0
