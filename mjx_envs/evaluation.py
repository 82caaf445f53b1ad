"""Vectorized LIBERO / LIBERO-Plus evaluation: every world of a batch is one episode.

    python evaluate.py --suite libero_object --perturb camera --level 3 --policy zero --out runs/eval

Episodes: ``--episodes-per-task`` per task (init state = episode index mod 50) and axis
(``--perturb all`` runs every axis); ``--suite libero_plus`` runs LIBERO-Plus's own task list (one
episode each, parameters from the task names, ``mjx_envs.perturb.from_plus_task``). Episodes of
one task run together, ``--num-worlds`` at a time, in one env whose worlds carry per-episode
:class:`~mjx_envs.perturb.Perturbation` parameters; the policy sees all worlds in one call per
replanning step. Protocol (LIBERO.md §12): 10 wait steps with [0,0,0,0,0,0,-1], then up to the
suite's max steps (220/280/300/520); success = the goal held after some policy step.

Output under ``--out``: ``episodes.jsonl`` (one line per finished episode, appended and fsynced
after every batch, so a crash loses at most the batch in flight; ``--resume`` skips the episodes
already there), ``results.json`` (summary + all episodes, written atomically at the end),
``timings.json`` (each env's build and batch seconds so far, rewritten after every batch),
``success.png`` (success per axis and level) and ``videos/*.mp4``.

Tasks whose ported scenes are identical (all ten of libero_spatial, all ten of libero_goal, and
libero_10's tasks 0 and 1; ``mjx_envs.env.scene_signature``) share one env (``merge_tasks``, on by
default; ``--no-merge-tasks`` turns it off): one env build and compilation per scene instead of
per task, and a batch of ``--num-worlds`` may hold episodes of several tasks, each world with its
own init state, goal and instruction. Tasks whose arenas, objects or fixtures differ (all ten of
libero_object; all ten of libero_10: its living room, its kitchen with a stove in two regions, a
cabinet and a wine rack, a microwave, and its study; ``mjx_envs.scene.union_groups``) share one
union scene the same way: one model with every task's arenas, objects and fixtures, where each
world stands its task's arena, robot base and mount, re-places its task's fixtures from the task's
own regions and parks the arenas, objects and fixtures its task lacks out of sight, and sees
through its task's agentview pose under its arena's lights (camera, light and background
perturbations are planned on the task's own scene and mapped by name and arena, so they mean the
same in either model). This applies to policies that read only observations and instructions (``zero``,
``random``, ``forewam``); ``scripted`` and ``replay`` plan per task. Our sampled layout episodes
share their scene's env too: a shift is planned on the task's own placement groups and moves, in
the env, the groups of the world's task (found by name; the env holds every task's groups, since
tasks of one scene may start their objects elsewhere). LIBERO-Plus's layout tasks share their scene's env: each loads its own init row
(appended to its task's rows) and shifts fixtures by name; those that add objects need
distractor slots, and a scene with such episodes runs all of its episodes in its scene with slots
(parked, out of sight, where an episode adds nothing). A union scene with slots holds every
stand-in category of its tasks once, and each task places its own (those of its own scene with
slots, matched by category). A full LIBERO-Plus run then needs 4 envs instead of 90 (one per
suite; 6 before libero_10's living room, kitchen and study shared a union, 2026-12-23, 9 before
its kitchen tasks did, 2026-12-22). A merged batch
draws other fixture poses than the same episodes run task by task (its reset key is the batch's).

``--jobs K`` runs the task ids in K worker processes at once (``python -m mjx_envs.evaluation
CONFIG``, each an evaluation of one task id in ``out/jobs/task<k>/`` (``<suite>_task<k>`` with
``--suite all``) with its own log), the first alone so that it fills the Warp and XLA caches.
Tasks that share an env (above) form one worker (``out/jobs/<suite>_tasks0-1-...``), started
right after the first; with ``--suite libero_plus`` too (a worker then runs one base suite's
tasks, ``plus_suites``), so that ``--jobs`` keeps the 4 envs of the merged LIBERO-Plus run. One
task's episodes are latency-bound at 50 worlds and pay an env build plus compilation; workers
overlap that and their host-side work per control step, but on one GPU not their stepping (four
workers side by side each stepped about 4x slower than one alone; BENCHMARKS.md, 2026-12-22). Finished workers' episodes are merged
into ``episodes.jsonl``; ``--resume`` merges those of an interrupted run first. Each worker
builds its own policy (a forewam checkpoint is loaded K times).

Policies (``--policy``): ``zero``, ``random``, ``replay:FILE`` (actions from a LIBERO-layout HDF5
``data/demo_i/actions`` for init state i, or an .npy/.npz ``actions`` [T, 7] for all), ``scripted``
(the privileged-state expert, ``mjx_envs.expert``) and ``forewam:CKPT[:STEPS]`` (a training
checkpoint; ``forewam_jax.policy.load_checkpoint_policy``; STEPS defaults to 10 denoising steps, 2 for a
ForeWAM-Flash checkpoint of ``train.py --stage flash``). A policy is called as
``policy(obs, ctx) -> actions [N, H, 7]`` (H >= 1), ``ctx`` holding the env state (privileged),
the per-world instructions and a PRNG key.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from mjx_envs import perturb as P
from mjx_envs.control import REFRESH_MODES
from mjx_envs.env import NUM_WAIT_STEPS, WARP_GRAPH_MODES, EpisodeProtocol, release_warp_graphs, run_episode
from mjx_envs.tasks import MAX_STEPS, get_suite, get_task
from mjx_envs.workers import run_first_alone, write_json_atomic

# forewam_jax.config.ACTION_KV_LAYOUTS, written out: mjx_envs imports without the model (a test checks they agree)
ACTION_KV_LAYOUTS = ("concat", "slots")

__all__ = ["EvalConfig", "EpisodeSpec", "plan_episodes", "run_evaluation", "make_policy", "summarize",
           "SUITE_CHOICES", "PERTURB_CHOICES"]

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
SUITE_CHOICES = SUITES + ("all", "libero_plus")
PERTURB_CHOICES = ("none",) + P.AXES + ("all",)


RENDER_CHOICES = ("auto", "replan", "always", "never")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    suite: str = "libero_object"
    perturb: str = "none"
    level: int = 3
    episodes_per_task: int = 50
    num_worlds: int = 50
    policy: str = "zero"
    replan_steps: int = 5
    max_steps: int | None = None  # None: the suite's (220/280/300/520)
    num_wait: int = NUM_WAIT_STEPS
    seed: int = 7
    out: str = "runs/eval"
    video: int = 0
    resume: bool = False
    image_size: int = 224
    tasks: tuple[int, ...] | None = None  # subset of task ids (default all 10)
    plus_categories: tuple[str, ...] | None = None  # libero_plus: subset of categories
    plus_suites: tuple[str, ...] | None = None  # libero_plus: subset of the four base suites (default all)
    bundle: str | None = None  # folder of ported scenes (bench/env_throughput.py export-bundle)
    text_cache: str | None = None  # forewam policies: instruction embeddings (python -m forewam_jax.text embed)
    robot_init: str = "libero_plus"  # libero_plus: dq acts through the controller (as upstream); joints: also start there
    layout: str = "mixed"  # layout axis: mixed (shift or added objects per episode, as LIBERO-Plus), shift, add
    # auto: images only if the policy needs them or videos are written, and then only on the steps a
    # replanning policy call reads (every step in a batch with videos); replan: so even for a policy
    # that needs none (what a vision policy costs, with the zero policy); always: every step; never
    render: str = "auto"
    progress: bool = True
    # forewam policies only, None = the checkpoint's: compute dtype, attention kernel, DiT layers per scan
    # step, how a denoising step joins its keys to the cache's (ForeWAMConfig.action_kv_layout)
    policy_dtype: str | None = None
    attention: str | None = None
    layer_unroll: int | None = None
    action_kv_layout: str | None = None
    # CCD slots per world (mjx_envs/env.py; None: as many as contacts). The convex narrowphase's scratch
    # buffers scale with it: batches of ~2,000 worlds and more need fewer (96-128) to fit a GPU
    naccdmax_per_world: int | None = None
    jobs: int = 1  # worker processes, one task id each (module docstring)
    merge_tasks: bool = True  # tasks of one scene share one env (module docstring)
    # the host reads the done flags every this many steps (run_episode's check_done_every; None: every
    # replan_steps, when the policy call reads its chunk back anyway); the records are the same for any
    # value, 1 makes the host wait for every step before queueing the next
    check_done_every: int | None = None
    # the control step's substeps per iteration of their scan (OSCConfig.substep_unroll): speed only,
    # the records are the same for any value (bench/step_profile.py --substep-unroll measures it)
    substep_unroll: int = 1
    # where the controller's per-substep robot kinematics come from (OSCConfig.refresh, REFRESH_MODES;
    # None: OSCConfig's default). Speed only: the modes agree to float32 rounding
    osc_refresh: str | None = None
    # how MJX-warp replays its kernels on a GPU (mjx_envs.env.WARP_GRAPH_MODES; None: the env's
    # default, mjx_envs.env.effective_warp_graph_mode). Speed and memory only: the records are the same
    warp_graph_mode: str | None = None

    def policy_execution(self) -> dict:
        """The set forewam execution overrides, as CheckpointPolicy's keyword arguments."""
        return {k: v for k, v in (("dtype", self.policy_dtype), ("attention", self.attention),
                                  ("layer_unroll", self.layer_unroll), ("action_kv_layout", self.action_kv_layout))
                if v is not None}

    def validate(self) -> None:
        if self.suite not in SUITE_CHOICES:
            raise ValueError(f"--suite must be one of {SUITE_CHOICES}, got {self.suite!r}")
        if self.perturb not in PERTURB_CHOICES:
            raise ValueError(f"--perturb must be one of {PERTURB_CHOICES}, got {self.perturb!r}")
        if self.level not in P.LEVELS:
            raise ValueError(f"--level must be one of {P.LEVELS}, got {self.level}")
        for name in ("episodes_per_task", "num_worlds", "replan_steps", "image_size", "jobs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {self.max_steps}")
        if self.video < 0:
            raise ValueError(f"--video must be >= 0, got {self.video}")
        if self.robot_init not in ("libero_plus", "joints"):
            raise ValueError(f"--robot-init must be libero_plus or joints, got {self.robot_init!r}")
        if self.layout not in P.LAYOUT_KINDS:
            raise ValueError(f"--layout must be one of {P.LAYOUT_KINDS}, got {self.layout!r}")
        if self.check_done_every is not None and self.check_done_every < 1:
            raise ValueError(f"check_done_every must be >= 1, got {self.check_done_every}")
        if self.naccdmax_per_world is not None and self.naccdmax_per_world < 1:
            raise ValueError(f"--naccdmax-per-world must be >= 1, got {self.naccdmax_per_world}")
        if self.warp_graph_mode is not None and self.warp_graph_mode not in WARP_GRAPH_MODES:
            raise ValueError(f"--warp-graph-mode must be one of {', '.join(WARP_GRAPH_MODES)}, got {self.warp_graph_mode!r}")
        if not isinstance(self.substep_unroll, int) or self.substep_unroll < 1:
            raise ValueError(f"--substep-unroll must be an int >= 1, got {self.substep_unroll!r}")
        if self.osc_refresh is not None and self.osc_refresh not in REFRESH_MODES:
            raise ValueError(f"--osc-refresh must be one of {', '.join(REFRESH_MODES)}, got {self.osc_refresh!r}")
        if self.render not in RENDER_CHOICES:
            raise ValueError(f"--render must be one of {', '.join(RENDER_CHOICES)}, got {self.render!r}")
        if self.render == "never" and self.video:
            raise ValueError("--video needs images: drop --render never")
        if self.tasks is not None:
            bad = [t for t in self.tasks if not 0 <= t < 10]
            if bad:
                raise ValueError(f"--tasks must be task ids in 0..9, got {bad}")
        if self.policy_dtype not in (None, "bfloat16", "float32"):
            raise ValueError(f"--policy-dtype must be bfloat16 or float32, got {self.policy_dtype!r}")
        if self.attention not in (None, "auto", "xla", "cudnn"):
            raise ValueError(f"--attention must be auto, xla or cudnn, got {self.attention!r}")
        if self.layer_unroll is not None and self.layer_unroll < 1:
            raise ValueError(f"--layer-unroll must be >= 1, got {self.layer_unroll}")
        if self.action_kv_layout not in (None,) + ACTION_KV_LAYOUTS:
            raise ValueError(f"--action-kv-layout must be one of {', '.join(ACTION_KV_LAYOUTS)}, "
                             f"got {self.action_kv_layout!r}")
        if self.policy_execution() and not self.policy.startswith("forewam:"):
            flags = ", ".join("--" + k.replace("_", "-") for k in ("policy_dtype", "attention", "layer_unroll",
                                                                   "action_kv_layout")
                              if getattr(self, k) is not None)
            raise ValueError(f"{flags} apply to forewam:CKPT policies only, not --policy {self.policy}")
        if self.plus_suites is not None:
            if self.suite != "libero_plus":
                raise ValueError(f"--plus-suites applies to --suite libero_plus only, not --suite {self.suite}")
            bad = [s for s in self.plus_suites if s not in SUITES]
            if bad or not self.plus_suites:
                raise ValueError(f"--plus-suites must be some of {SUITES}, got {list(self.plus_suites)}")
        if self.suite == "libero_plus" and self.perturb not in ("none", "all"):
            raise ValueError("--suite libero_plus takes its perturbations from LIBERO-Plus's task list; "
                             "use --plus-categories to select axes, not --perturb")


@dataclasses.dataclass
class EpisodeSpec:
    key: str
    suite: str
    task: int
    episode: int
    init_id: int
    axis: str  # 'none' or one of perturb.AXES
    level: int | None
    params: dict  # {"arrays", "values"} (perturb.sample / from_plus_task), {} = nominal
    instruction: str
    init_row: np.ndarray | None = None  # LIBERO-Plus layout tasks: their own init state
    skip_reason: str = ""
    distractors: bool = False  # runs in the scene with distractor slots (layout axis)


# ----------------------------------------------------------------------------------------------
# planning
# ----------------------------------------------------------------------------------------------
def _suites(cfg: EvalConfig) -> tuple[str, ...]:
    if cfg.suite in ("all", "libero_plus"):
        return SUITES
    return (cfg.suite,)


def plan_episodes(cfg: EvalConfig, targets_for: Callable[..., P.Targets]) -> list[EpisodeSpec]:
    """All episodes of the run, in execution order (grouped by suite and task).
    ``targets_for(suite, task, distractors)``: the :class:`~mjx_envs.perturb.Targets` of a task's
    scene (with distractor slots if asked)."""
    out: list[EpisodeSpec] = []
    task_ids = cfg.tasks if cfg.tasks is not None else tuple(range(10))
    if cfg.suite == "libero_plus":
        from mjx_envs import libero_plus

        cats = cfg.plus_categories or P.AXES
        for c in cats:
            if c not in P.AXES:
                raise ValueError(f"--plus-categories must be in {P.AXES}, got {c!r}")
        for suite in (s for s in SUITES if s in (cfg.plus_suites or SUITES)):
            for t in task_ids:
                plus = [p for p in libero_plus.load_tasks(suite) if p.base_task == t and p.category in cats]
                if not plus:
                    continue
                for p in plus:
                    ok, why = P.supported_plus(p)
                    rng = P.episode_rng(cfg.seed, p.category, suite, t, p.task_id)
                    dist = bool(p.category == "layout" and p.added_objects)
                    row = added = None
                    if ok and p.category == "layout" and p.own_init:
                        row = libero_plus.plus_init_states(p)[0]
                        if dist:  # the added objects' poses place our stand-ins; the rest is the base layout
                            row, added = libero_plus.split_added_objects(
                                p, row, targets_for(suite, t, True).init_state_len)
                    params = P.from_plus_task(targets_for(suite, t, dist), p, rng, added) if ok else {}
                    out.append(EpisodeSpec(key=f"libero_plus/{p.name}", suite=suite, task=t, episode=p.task_id,
                                           init_id=0, axis=p.category, level=P.plus_level(p), params=params,
                                           instruction=p.instruction, init_row=row, skip_reason=why,
                                           distractors=dist))
        return out
    axes = ("none",) if cfg.perturb == "none" else (P.AXES if cfg.perturb == "all" else (cfg.perturb,))
    for suite in _suites(cfg):
        tasks = get_suite(suite)
        for t in task_ids:
            for axis in axes:
                # layout episodes that may add objects run in the scene with distractor slots
                dist = axis == "layout" and cfg.layout != "shift"
                tg = targets_for(suite, t, dist) if axis != "none" else None
                for e in range(cfg.episodes_per_task):
                    params, level, instr = {}, None, tasks[t].language
                    if axis != "none":
                        level = cfg.level
                        params = P.sample(tg, axis, level, P.episode_rng(cfg.seed, axis, suite, t, e),
                                          suite=suite, task=t, layout=cfg.layout)
                        instr = params["values"].get("instruction", instr)
                    key = f"{suite}/{t}/{axis}" + (f"/L{level}" if level else "") + f"/{e}"
                    out.append(EpisodeSpec(key=key, suite=suite, task=t, episode=e, init_id=e % 50, axis=axis,
                                           level=level, params=params, instruction=instr, distractors=dist))
    return out


# ----------------------------------------------------------------------------------------------
# policies
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class PolicyContext:
    state: Any  # env State (privileged; for the scripted expert)
    instructions: list[str]
    rng: Any
    env: Any
    init_ids: np.ndarray
    t: int  # policy step index (from 0) of the first action of the chunk


def _check_horizon(horizon) -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"a policy's horizon (actions per chunk) must be an int >= 1, got {horizon!r}")
    return int(horizon)


class ZeroPolicy:
    """All-zero action chunks of ``horizon`` actions [N, horizon, 7]. The evaluation builds it with
    ``horizon = --replan-steps``, so that it is called, and its images rendered (``--render
    replan``), exactly as often as a replanning policy: a one-action chunk would make the loop
    replan, and render, on every step (what the throughput rows before 2026-12-25 measured)."""

    name = "zero"
    multi_task = True  # reads nothing task-specific: may run worlds of several tasks in one call
    needs_images = False

    def __init__(self, horizon: int = 5):
        self.horizon = _check_horizon(horizon)

    def __call__(self, obs, ctx):
        return np.zeros((len(ctx.instructions), self.horizon, 7), np.float32)


class RandomPolicy:
    """Uniform actions in [-1, 1], a fresh [N, horizon, 7] chunk per call (``horizon`` as for
    :class:`ZeroPolicy`); every executed action is an independent draw whatever the horizon."""

    name = "random"
    multi_task = True
    needs_images = False

    def __init__(self, seed: int = 0, horizon: int = 5):
        self.r = np.random.default_rng(seed)
        self.horizon = _check_horizon(horizon)

    def __call__(self, obs, ctx):
        return self.r.uniform(-1, 1, size=(len(ctx.instructions), self.horizon, 7)).astype(np.float32)


class ReplayPolicy:
    """Open-loop replay: init state i replays ``data/demo_i/actions`` of a LIBERO-layout HDF5
    (worlds without a demo get zeros after their demo ends), or one [T, 7] array for all worlds."""

    needs_images = False
    multi_task = False  # demos are keyed by init state of one task

    def __init__(self, path: str):
        p = Path(path)
        if not p.exists():
            raise ValueError(f"replay file {path!r} does not exist")
        self.by_init: dict[int, np.ndarray] = {}
        self.common: np.ndarray | None = None
        if p.suffix in (".h5", ".hdf5"):
            import h5py

            try:
                with h5py.File(p, "r") as f:
                    if "data" not in f:
                        raise ValueError(f"{path}: no 'data' group (LIBERO layout: data/demo_i/actions)")
                    for k in f["data"]:
                        if k.startswith("demo_") and "actions" in f["data"][k]:
                            self.by_init[int(k.split("_")[1])] = np.asarray(f["data"][k]["actions"], np.float32)
            except OSError as e:
                raise ValueError(f"cannot read replay file {path}: {e}") from e
            if not self.by_init:
                raise ValueError(f"{path}: no data/demo_i/actions datasets")
        else:
            arr = np.load(p)
            arr = arr["actions"] if hasattr(arr, "files") else arr
            if arr.ndim != 2 or arr.shape[1] != 7:
                raise ValueError(f"{path}: actions must have shape [T, 7], got {arr.shape}")
            self.common = arr.astype(np.float32)
        self.name = f"replay:{p.name}"

    def __call__(self, obs, ctx):
        out = np.zeros((len(ctx.instructions), 1, 7), np.float32)
        for i, iid in enumerate(ctx.init_ids):
            a = self.common if self.common is not None else self.by_init.get(int(iid))
            if a is not None and ctx.t < len(a):
                out[i, 0] = a[ctx.t]
        return out


class ScriptedPolicy:
    """The privileged-state expert (``mjx_envs.expert``), one expert state per env batch."""

    name = "scripted"
    needs_images = False
    multi_task = False  # plans from one task's goal

    def __init__(self, seed: int = 0):
        self.seed = seed
        self._env = None

    @staticmethod
    def supports(suite: str, task: int) -> tuple[bool, str]:
        from mjx_envs import expert

        if expert.supported(suite, task):
            return True, ""
        return False, "the scripted expert has no plan for this task (see mjx_envs.expert.plan_for_goal)"

    def __call__(self, obs, ctx):
        import jax

        from mjx_envs import expert

        if ctx.env is not self._env:
            self._env = ctx.env
            self._expert = expert.ScriptedExpert(ctx.env)
            self._act = jax.jit(self._expert.act)
            self._es = None
        if ctx.t == 0 or self._es is None:
            self._es = self._expert.init(ctx.state, jax.random.PRNGKey(self.seed + int(ctx.init_ids[0])))
        a, self._es = self._act(self._es, ctx.state)
        return np.asarray(a)[:, None]


def make_policy(spec: str, seed: int = 0, text_cache: str | None = None, execution: dict | None = None,
                horizon: int = 5):
    """``--policy`` string -> policy object (module docstring). ``execution``: a forewam policy's dtype,
    attention and layer_unroll overrides (EvalConfig.policy_execution). ``horizon``: the chunk length
    of the ``zero`` and ``random`` stand-ins (the evaluation passes ``--replan-steps``)."""
    if spec == "zero":
        return ZeroPolicy(horizon)
    if spec == "random":
        return RandomPolicy(seed, horizon)
    if spec == "scripted":
        return ScriptedPolicy(seed)
    if spec.startswith("replay:"):
        return ReplayPolicy(spec.split(":", 1)[1])
    if spec.startswith("forewam:"):
        from forewam_jax.policy import load_checkpoint_policy

        rest = spec.split(":", 1)[1]
        steps = None  # the checkpoint's default: 2 for a Flash checkpoint (meta flash.num_steps), else 10
        if ":" in rest and rest.rsplit(":", 1)[1].isdigit():
            rest, s = rest.rsplit(":", 1)
            steps = int(s)
        return load_checkpoint_policy(rest, num_steps=steps, text_cache=text_cache, **(execution or {}))
    raise ValueError(f"--policy must be zero, random, scripted, replay:FILE or forewam:CKPT[:STEPS]; got {spec!r}")


# ----------------------------------------------------------------------------------------------
# running
# ----------------------------------------------------------------------------------------------
def _make_env(cfg: EvalConfig, task_scenes: list[tuple], suite: str, tasks: list[int], n: int,
              extra_rows: list[np.ndarray], image_size: int, render: bool = True):
    """The env of ``tasks`` (one, or several of one scene); ``task_scenes[k]`` =
    ``mjx_envs.scene.task_scene(...)`` of ``tasks[k]`` (loaded once per task). ``extra_rows``:
    {task: init rows appended to that task's} (LIBERO-Plus layout tasks' own states)."""
    import mjx_envs
    from mjx_envs.control import OSCConfig

    horizon = (cfg.max_steps or MAX_STEPS[suite]) + cfg.num_wait
    kw = dict(num_worlds=n, image_size=image_size, render=render, horizon=horizon,
              robot_init_joints=cfg.robot_init == "joints",
              osc_config=OSCConfig(substep_unroll=cfg.substep_unroll,
                                   **({} if cfg.osc_refresh is None else {"refresh": cfg.osc_refresh})))
    if cfg.naccdmax_per_world is not None:
        kw["naccdmax_per_world"] = cfg.naccdmax_per_world
    if cfg.warp_graph_mode is not None:
        kw["warp_graph_mode"] = cfg.warp_graph_mode
    rows = [np.concatenate([r, np.stack(extra_rows[t])], axis=0) if extra_rows.get(t) else r
            for t, (_, r) in zip(tasks, task_scenes)]
    if len(tasks) > 1:
        return mjx_envs.make(suite, list(tasks), scene=[sc for sc, _ in task_scenes], init_states=rows, **kw)
    return mjx_envs.make(suite, tasks[0], scene=task_scenes[0][0], init_states=rows[0], **kw)


def _read_done(path: Path, quiet: bool = False) -> dict[str, dict]:
    done: dict[str, dict] = {}
    if not path.exists():
        return done
    with open(path) as f:
        for i, line in enumerate(f):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                # a torn last line from a crash (or one being written): everything before it is kept
                if not quiet:
                    print(f"[evaluate] ignoring unreadable line {i + 1} of {path}", file=sys.stderr)
                continue
            done[rec["key"]] = rec
    return done


def _upright(img: np.ndarray) -> np.ndarray:
    return img[::-1]  # robosuite convention (row 0 = bottom) -> upright


class _Video:
    def __init__(self, path: Path, fps: int = 20):
        self.path, self.fps, self.frames = path, fps, []

    def add(self, agent: np.ndarray, wrist: np.ndarray):
        self.frames.append(np.concatenate([_upright(agent), _upright(wrist)], axis=1))

    def close(self):
        import cv2

        if not self.frames:
            return
        h, w = self.frames[0].shape[:2]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp.mp4")
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
        for fr in self.frames:
            vw.write(np.ascontiguousarray(fr[..., ::-1]))
        vw.release()
        os.replace(tmp, self.path)


def _run_batch(env, specs: list[EpisodeSpec], policy, cfg: EvalConfig, videos: dict[int, _Video], batch_seed: int,
               stats: dict | None = None):
    """Run len(specs) <= env.num_worlds episodes (padded with copies of the last) with LIBERO's
    protocol (``mjx_envs.env.run_episode``), replanning every ``cfg.replan_steps``. Returns records;
    ``stats["first_step_s"]``: seconds until the reset and the first step had run (their
    compilation included, when the env's first batch)."""
    import jax

    t_start = time.time()

    n = env.num_worlds
    pad = specs + [specs[-1]] * (n - len(specs))
    pert = P.stack([s.params for s in pad], env.targets, env.params.mx.body_pos.dtype, tasks=[s.task for s in pad])
    init_ids = np.array([s.init_id for s in pad], np.int64)
    instructions = [s.instruction for s in pad]
    tasks = np.array([s.task for s in pad]) if len(env.task_ids) > 1 else None
    protocol = EpisodeProtocol(num_wait=cfg.num_wait, max_steps={env.suite: cfg.max_steps or MAX_STEPS[env.suite]})
    box = {"chunk": None, "j": 0, "key": jax.random.PRNGKey(batch_seed + 1), "active": None}

    def replans(t=None):  # whether the next act(obs, t, ...) calls the policy, i.e. reads obs's images
        chunk = box["chunk"]
        return chunk is None or box["j"] >= min(cfg.replan_steps, chunk.shape[1])

    def act(obs, t, state):
        if videos:  # the worlds this step counts for (their frames); read only then: it waits for the step
            box["active"] = ~np.asarray(state.done)
        if replans():
            box["key"], sub = jax.random.split(box["key"])
            ctx = PolicyContext(state=state, instructions=instructions, rng=sub, env=env, init_ids=init_ids, t=t)
            chunk = box["chunk"] = np.asarray(policy(obs, ctx), np.float32)
            if chunk.ndim != 3 or chunk.shape[0] != n or chunk.shape[2] != 7:
                raise ValueError(f"policy {getattr(policy, 'name', policy)} returned actions of shape {chunk.shape}, "
                                 f"expected [{n}, H, 7]")
            if not np.all(np.isfinite(chunk)):
                raise ValueError(f"policy {getattr(policy, 'name', policy)} returned non-finite actions")
            box["j"] = 0
        box["j"] += 1
        return np.clip(box["chunk"][:, box["j"] - 1], -1.0, 1.0)

    def record(t, state, obs):
        if stats is not None and "first_step_s" not in stats:
            jax.block_until_ready(state.data.qpos)
            stats["first_step_s"] = round(time.time() - t_start, 2)
        if t < 0 or not videos:
            return
        a, w = np.asarray(obs["agentview_image"]), np.asarray(obs["robot0_eye_in_hand_image"])
        for i, v in videos.items():
            if box["active"][i]:
                v.add(a[i], w[i])

    # videos record every step's frames; else only the steps a policy call reads are rendered
    every_step = cfg.render == "always" or bool(videos)
    r = run_episode(env, act, rng=jax.random.PRNGKey(batch_seed), init_ids=init_ids, protocol=protocol,
                    callback=record, perturb=pert, policy_gets_state=True, tasks=tasks,
                    needs_images=None if every_step else replans,
                    check_done_every=cfg.check_done_every or cfg.replan_steps)
    success, steps = r["success"], r["steps"]
    failed = r["failed"]
    recs = []
    for i, s in enumerate(specs):
        recs.append({"key": s.key, "suite": s.suite, "task": s.task, "task_name": get_task(s.suite, s.task).name,
                     "episode": s.episode, "init_id": int(s.init_id), "axis": s.axis, "level": s.level,
                     "params": s.params.get("values", {}) if s.params else {}, "instruction": s.instruction,
                     "success": bool(success[i]), "steps": int(steps[i]), "failed": bool(failed[i]),
                     "reason": ("unstable: non-finite state or simulator buffer overflow" if failed[i]
                                else ("success" if success[i] else "max steps reached"))})
    return recs


def summarize(records: Sequence[dict]) -> dict:
    """Success rates per suite/task, per axis/level, and overall (skipped episodes excluded)."""
    def rate(rs):
        rs = [r for r in rs if not r.get("skipped")]
        return {"episodes": len(rs), "successes": int(sum(r["success"] for r in rs)),
                "success_rate": (sum(r["success"] for r in rs) / len(rs)) if rs else None}

    out: dict[str, Any] = {"overall": rate(records), "suites": {}, "axes": {}}
    for suite in sorted({r["suite"] for r in records}):
        rs = [r for r in records if r["suite"] == suite]
        out["suites"][suite] = rate(rs)
        out["suites"][suite]["tasks"] = {str(t): rate([r for r in rs if r["task"] == t])
                                         for t in sorted({r["task"] for r in rs})}
    for axis in sorted({r["axis"] for r in records}):
        rs = [r for r in records if r["axis"] == axis]
        out["axes"][axis] = rate(rs)
        out["axes"][axis]["levels"] = {str(l): rate([r for r in rs if r["level"] == l])
                                       for l in sorted({r["level"] for r in rs if r["level"] is not None})}
    out["skipped"] = int(sum(bool(r.get("skipped")) for r in records))
    return out


def format_table(summary: dict) -> str:
    def pct(x):
        return "  -  " if x["success_rate"] is None else f"{100 * x['success_rate']:5.1f}"

    lines = ["suite            " + " ".join(f"{t:>6}" for t in range(10)) + "   mean   (episodes)"]
    for suite, s in summary["suites"].items():
        cells = [pct(s["tasks"][str(t)]) if str(t) in s["tasks"] else "   . " for t in range(10)]
        lines.append(f"{suite:<16} " + " ".join(f"{c:>6}" for c in cells) + f"  {pct(s):>5}   ({s['episodes']})")
    if len(summary["axes"]) > 1 or "none" not in summary["axes"]:
        lines.append("")
        lines.append("axis          " + " ".join(f"  L{l}  " for l in P.LEVELS) + "   all")
        for axis, a in summary["axes"].items():
            cells = [pct(a["levels"][str(l)]) if str(l) in a["levels"] else "  .  " for l in P.LEVELS]
            lines.append(f"{axis:<12} " + " ".join(f"{c:>6}" for c in cells) + f"  {pct(a):>5}")
    o = summary["overall"]
    lines.append(f"overall success {pct(o).strip()}% over {o['episodes']} episodes"
                 + (f" ({summary['skipped']} skipped)" if summary["skipped"] else ""))
    return "\n".join(lines)


def _plot(summary: dict, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("[evaluate] matplotlib is not installed: no success.png", file=sys.stderr)
        return False
    axes = [a for a in summary["axes"]]
    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(axes)), 3.2))
    width = 0.8 / 6
    drawn = False
    for k, lvl in enumerate(("all",) + tuple(str(l) for l in P.LEVELS)):
        xs, ys = [], []
        for i, a in enumerate(axes):
            d = summary["axes"][a] if lvl == "all" else summary["axes"][a]["levels"].get(lvl)
            if d and d["success_rate"] is not None:
                xs.append(i + (k - 2.5) * width)
                ys.append(100 * d["success_rate"])
        if xs:
            ax.bar(xs, ys, width, label="all levels" if lvl == "all" else f"level {lvl}")
            drawn = True
    ax.set_xticks(range(len(axes)), axes)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    if drawn:
        ax.legend(fontsize=7, ncol=3)
    else:
        ax.text(0.5, 0.5, "no episodes ran (all skipped)", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
    return True


def _worker_units(cfg: EvalConfig, todo: list[EpisodeSpec], merged: Callable[[str, int], set[str]]
                  ) -> dict[str, tuple[str | None, tuple[int, ...]]]:
    """``--jobs`` units of work, {folder name: (suite or None for all of ``cfg.suite``'s suites, task
    ids)}, in start order. One per task id, except that tasks of one suite whose episodes may share
    an env form one unit: ``merged(suite, task)`` gives the keys of the envs a task's episodes may
    share (empty if none), and tasks linked by a key, directly or through
    others, are one unit (with LIBERO-Plus a task's layout episodes with added objects run in
    another env than its other episodes). The first unit runs alone (it fills the kernel caches),
    so a one-task unit goes first; the merged units, the largest, start next. Units name their
    suite (``<suite>_task<k>``, ``<suite>_tasks0-1-...``) unless the run has one suite and no merge."""
    if not any(merged(s.suite, s.task) for s in todo):
        return {f"task{t}": (None, (t,)) for t in sorted({s.task for s in todo})}
    # tasks linked by a shared key: union-find over (suite, task), then components in plan order
    parent: dict[tuple, tuple] = {}

    def find(x):
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    order: list[tuple[str, int]] = []
    for s in todo:
        node = (s.suite, s.task)
        if node not in parent:
            order.append(node)
            find(node)
            for k in sorted(merged(*node)):
                parent[find(node)] = find((s.suite, "key", k))
    comps: dict[tuple, list[tuple[str, int]]] = {}
    for node in order:
        comps.setdefault(find(node), []).append(node)
    named = cfg.suite in ("all", "libero_plus")
    single, multi = {}, {}
    for nodes in comps.values():
        suite, ts = nodes[0][0], tuple(t for _, t in nodes)
        if len(ts) == 1:
            single[f"{suite}_task{ts[0]}" if named else f"task{ts[0]}"] = (suite, ts)
        else:
            multi[f"{suite}_tasks{'-'.join(map(str, ts))}"] = (suite, ts)
    names = list(single)
    order_names = names[:1] + list(multi) + names[1:]
    both = {**single, **multi}
    return {n: both[n] for n in order_names}


def _unit_config(cfg: EvalConfig, suite: str | None, tasks: tuple[int, ...]) -> dict:
    """The EvalConfig fields that restrict a ``--jobs`` worker to its unit (same plan, keys and seeds)."""
    if suite is None:
        return {"tasks": tasks}
    if cfg.suite == "libero_plus":
        return {"plus_suites": (suite,), "tasks": tasks}
    return {"suite": suite, "tasks": tasks}


def _run_workers(cfg: EvalConfig, out: Path, units: dict[str, tuple[str | None, tuple[int, ...]]],
                 todo: list[EpisodeSpec], done: dict, write: Callable[[list[dict]], None], bar,
                 videos: int) -> list[dict]:
    """``--jobs``: one worker process per unit (:func:`_worker_units`), at most ``cfg.jobs`` at once,
    the first alone. Each is ``run_evaluation`` of that unit's suite and task ids (same plan, seeds
    and keys) in ``out/jobs/<unit>/`` with ``resume``; a finished worker's new episodes go to
    ``write``. The bar follows the workers' episode files. Returns the workers' env timings; a
    failed worker raises RuntimeError naming its log after the others have finished."""

    def mine(u, suite, task) -> bool:
        su, ts = units[u]
        return (su is None or su == suite) and task in ts

    per_unit = {u: sum(1 for s in todo if mine(u, s.suite, s.task)) for u in units}
    env = dict(os.environ)
    if "XLA_PYTHON_CLIENT_MEM_FRACTION" not in env:
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # K processes share the GPU
    seen, timings, failures, logs = set(), [], [], {}
    n_succ, t0 = [0, 0], time.time()  # n_succ: successes, run episodes (this call)
    budget = [videos]

    def start(t):
        d = out / "jobs" / t
        d.mkdir(parents=True, exist_ok=True)
        nv = min(budget[0], per_unit[t])
        budget[0] -= nv
        # episodes of this unit already in the main file (an earlier serial run) are not redone
        have = _read_done(d / "episodes.jsonl")
        known = [r for k, r in done.items() if mine(t, r["suite"], r["task"]) and k not in have]
        if known:
            with open(d / "episodes.jsonl", "a") as f:
                f.write("".join(json.dumps(r) + "\n" for r in known))
        seen.update(have)
        suite, tasks = units[t]
        sub = dataclasses.replace(cfg, **_unit_config(cfg, suite, tasks), out=str(d), resume=True, jobs=1,
                                  progress=False, video=nv)
        write_json_atomic(d / "config.json", dataclasses.asdict(sub))
        logs[t] = open(d / "log.txt", "a")
        return subprocess.Popen(_worker_cmd(d / "config.json"), stdout=logs[t], stderr=subprocess.STDOUT, env=env)

    def progress(t):
        recs = _read_done(out / "jobs" / t / "episodes.jsonl", quiet=True)
        new = [r for k, r in recs.items() if k not in done and k not in seen]
        seen.update(r["key"] for r in new)
        if new:
            n_succ[0] += sum(bool(r["success"]) for r in new)
            n_succ[1] += sum(not r.get("skipped") for r in new)
            bar.update(len(new))
            bar.set_postfix(success=f"{100 * n_succ[0] / max(n_succ[1], 1):.1f}%",
                            eps_per_s=f"{n_succ[1] / max(time.time() - t0, 1e-9):.2f}")

    def exited(t, rc):
        d = out / "jobs" / t
        logs.pop(t).close()
        merged = [r for k, r in _read_done(d / "episodes.jsonl", quiet=True).items() if k not in done]
        write(merged)
        done.update((r["key"], r) for r in merged)
        for v in sorted((d / "videos").glob("*.mp4")):  # videos where a serial run puts them
            (out / "videos").mkdir(exist_ok=True)
            os.replace(v, out / "videos" / v.name)
        if rc == 0:
            timings.extend(json.loads((d / "results.json").read_text())["summary"]["timings"])
        else:
            su, ts = units[t]
            if len(ts) == 1:
                what = f"task {ts[0]}" if su in (None, cfg.suite) else f"{su} task {ts[0]}"
            else:
                what = f"{su} tasks {list(ts)}"
            failures.append(f"{what} (exit {rc}, log {d / 'log.txt'})")

    run_first_alone(list(units), cfg.jobs, start, exited, on_poll=progress)
    if failures:
        raise RuntimeError(f"evaluation worker(s) failed: {'; '.join(failures)}; their finished episodes are kept "
                           "(rerun with --resume)")
    return timings


def _worker_cmd(config_path: Path) -> list[str]:
    return [sys.executable, "-m", "mjx_envs.evaluation", str(config_path)]


def _worker_main(config_path: str) -> int:
    """``python -m mjx_envs.evaluation CONFIG.json``: one ``--jobs`` worker."""
    d = json.loads(Path(config_path).read_text())
    for k in ("tasks", "plus_categories", "plus_suites"):
        if d.get(k) is not None:
            d[k] = tuple(d[k])
    run_evaluation(EvalConfig(**d))
    return 0


def _batch_seed(seed: int, suite: str, task: int, first: int) -> int:
    """Env reset key of a batch: stable across processes (no Python hash randomisation)."""
    return (int(seed) * 1_000_003 + P.SUITE_INDEX.get(suite, 9) * 100_000 + int(task) * 10_000 + int(first)) % (2**31)


def run_evaluation(cfg: EvalConfig, policy=None) -> dict:
    """Run (or resume) an evaluation; returns the summary (also in ``out/results.json``)."""
    cfg.validate()
    if cfg.jobs > 1 and policy is not None:
        raise ValueError("--jobs > 1 builds the policy in each worker from --policy; it cannot run a policy object")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "episodes.jsonl"
    worker_files = sorted((out / "jobs").glob("*/episodes.jsonl"))
    if not cfg.resume and (jsonl.exists() and jsonl.stat().st_size > 0
                           or any(f.stat().st_size > 0 for f in worker_files)):
        raise ValueError(f"{jsonl if jsonl.exists() and jsonl.stat().st_size > 0 else worker_files[0]} already holds "
                         "episodes; pass --resume to continue that run or choose another --out")
    done = _read_done(jsonl) if cfg.resume else {}
    for f in worker_files if cfg.resume else ():  # an interrupted --jobs run: its workers' finished episodes
        done.update({k: r for k, r in _read_done(f).items() if k not in done})
    if done or (cfg.resume and jsonl.exists()):
        # drop a torn last line (crash mid-write) so that appended records start on a fresh line
        tmp = jsonl.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in done.values()))
        os.replace(tmp, jsonl)
    policy = policy if policy is not None else make_policy(cfg.policy, cfg.seed, cfg.text_cache, cfg.policy_execution(),
                                                                     horizon=cfg.replan_steps)
    image_size = getattr(policy, "image_size", None) or cfg.image_size
    # Render only when someone looks: a vision policy, videos, or --render replan / always (and then,
    # but for always, only the steps whose images a replanning policy call reads: _run_batch).
    render = {"always": True, "replan": True, "never": False}.get(
        cfg.render, getattr(policy, "needs_images", True) or cfg.video > 0)

    from mjx_envs.scene import task_scene, union_groups, union_has_slots, union_scene, union_task_scenes

    scenes: dict[tuple[str, int, bool], tuple] = {}  # one scene load per task (and slots), for planning and the env
    unions: dict[tuple[str, tuple[int, ...], bool], tuple] = {}  # union scenes, once per group (and slots)
    union_of: dict[str, dict[int, tuple[int, ...]]] = {}  # suite -> {task: its union group}

    def union_group(suite, task) -> tuple[int, ...] | None:
        if suite not in union_of:
            union_of[suite] = {t: g for g in union_groups(suite, cfg.bundle) for t in g}
        return union_of[suite].get(task)

    targets_cache: dict[tuple[str, int, bool], P.Targets] = {}

    def scene_for(suite, task, distractors=False):
        k = (suite, task, bool(distractors))
        if k not in scenes:
            scenes[k] = task_scene(suite, task, cfg.bundle, distractors=bool(distractors))
        return scenes[k]

    def group_union(suite, tasks, key) -> tuple[int, ...] | None:
        """The union group whose scene an env group (``group_key``'s scene key) runs in, else None."""
        return union_group(suite, tasks[0]) if isinstance(key, str) and key.startswith("union") else None

    def group_scenes(suite, tasks, key, dist):
        """(scene, init rows) of each task of an env group: from its union scene, else its own."""
        g = group_union(suite, tasks, key)
        if g is None or len(tasks) == 1:
            return [scene_for(suite, t, dist) for t in tasks]  # a lone task runs in its own scene
        if (suite, g, dist) not in unions:
            unions[(suite, g, dist)] = union_scene(suite, g, cfg.bundle, distractors=dist)
        return union_task_scenes(unions[(suite, g, dist)], g, tasks)

    def targets_for(suite, task, distractors=False):
        k = (suite, task, bool(distractors))
        if k not in targets_cache:
            targets_cache[k] = P.Targets.from_model(*scene_for(*k)[0])
        return targets_cache[k]

    specs = plan_episodes(cfg, targets_for)
    todo = [s for s in specs if s.key not in done]
    meta = {"config": dataclasses.asdict(cfg), "policy": getattr(policy, "name", str(cfg.policy)),
            "episodes_planned": len(specs), "render": render}
    write_json_atomic(out / "run.json", meta)
    print(f"[evaluate] {len(specs)} episodes planned, {len(specs) - len(todo)} already done, {len(todo)} to run "
          f"({cfg.num_worlds} worlds per batch, policy {meta['policy']})", file=sys.stderr)

    from tqdm import tqdm

    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), disable=not cfg.progress, unit="ep",
               dynamic_ncols=True)
    n_succ = sum(r["success"] for r in done.values() if not r.get("skipped"))
    n_run = n_run0 = sum(1 for r in done.values() if not r.get("skipped"))
    t0 = time.time()
    videos_left = max(0, cfg.video - sum(1 for _ in (out / "videos").glob("*.mp4"))) if (out / "videos").exists() \
        else cfg.video
    timings: list[dict] = []
    with open(jsonl, "a") as fout:
        def write(recs):
            for r in recs:
                fout.write(json.dumps(r) + "\n")
            fout.flush()
            os.fsync(fout.fileno())

        merge = cfg.merge_tasks and bool(getattr(policy, "multi_task", False))
        scene_keys: dict[tuple[str, int, bool], str] = {}

        def scene_key(s: EpisodeSpec) -> str | None:
            """The key of the scene whose env this episode may share with other tasks' (merge), else None.
            LIBERO-Plus's layout tasks shift fixtures only (by name; their objects come from their own
            init rows, appended to their task's rows), so they share their scene's env."""
            if not merge:
                return None
            # a union scene's tasks (no need to load the task's own scene); background textures,
            # stand-ins and our sampled layout shifts are planned on the task's own scene and
            # resolved by name against the env's model (perturb.stack)
            g = union_group(s.suite, s.task)
            if g is not None and (not s.distractors or union_has_slots(s.suite, g, cfg.bundle)):
                return f"union{'+slots' if s.distractors else ''} {s.suite} {'-'.join(map(str, g))}"
            k = (s.suite, s.task, bool(s.distractors))
            if k not in scene_keys:
                import hashlib

                from mjx_envs.env import scene_signature

                sig = sorted(scene_signature(*scene_for(*k)[0]).items())
                digest = hashlib.sha256(repr(sig).encode()).hexdigest()
                scene_keys[k] = ("scene+slots " if s.distractors else "scene ") + digest
            return scene_keys[k]

        if merge:
            # a scene some of whose episodes add objects runs all its episodes in its env with
            # distractor slots (the others keep the slots parked, out of sight and pinned): one env
            # per scene instead of two, and fuller batches
            slot_keys = {scene_key(s) for s in todo if s.distractors}
            for s in todo if slot_keys else ():
                if not s.distractors and scene_key(dataclasses.replace(s, distractors=True)) in slot_keys:
                    s.distractors = True

        def group_key(s: EpisodeSpec) -> tuple:
            """Episodes with equal keys run in one env: a task's own, or (merge) its scene's."""
            k = scene_key(s)
            return (s.suite, s.task if k is None else k, bool(s.distractors))

        groups: dict[tuple, list[EpisodeSpec]] = {}
        task_scene_keys: dict[tuple[str, int], set[str]] = {}  # tasks some of whose episodes may share an env
        for s in todo if cfg.jobs > 1 else ():
            k = scene_key(s)
            if k is not None:
                task_scene_keys.setdefault((s.suite, s.task), set()).add(k)

        def merged(suite, task):  # the scene keys of the envs a task's episodes may share (empty: none)
            return task_scene_keys.get((suite, task), set())

        units = _worker_units(cfg, todo, merged) if cfg.jobs > 1 else {}
        if cfg.jobs > 1 and len(units) > 1:
            timings = _run_workers(cfg, out, units, todo, done, write, bar, videos_left)
        else:
            for s in todo:
                groups.setdefault(group_key(s), []).append(s)
        supported: dict[tuple[str, int], tuple[bool, str]] = {}
        for (suite, gkey, dist), group in groups.items():
            for s in group:
                if (s.suite, s.task) not in supported:
                    supported[(s.suite, s.task)] = (policy.supports(s.suite, s.task) if hasattr(policy, "supports")
                                                    else (True, ""))
                ok, why = supported[(s.suite, s.task)]
                if not ok:
                    s.skip_reason = s.skip_reason or why
            skipped = [s for s in group if s.skip_reason]
            if skipped:
                write([{"key": s.key, "suite": s.suite, "task": s.task, "episode": s.episode, "axis": s.axis,
                        "level": s.level, "skipped": True, "reason": s.skip_reason, "success": False,
                        "steps": 0, "failed": False, "init_id": s.init_id, "params": {},
                        "instruction": s.instruction} for s in skipped])
                bar.update(len(skipped))
            group = [s for s in group if not s.skip_reason]
            if not group:
                continue
            tasks = list(dict.fromkeys(s.task for s in group))
            extra = {t: [s.init_row for s in group if s.task == t and s.init_row is not None] for t in tasks}
            n = min(cfg.num_worlds, len(group))
            tb = time.time()
            task_scenes = group_scenes(suite, tasks, gkey, dist)
            env = _make_env(cfg, task_scenes, suite, tasks, n, extra, image_size, render)
            timing = {"suite": suite, "task": tasks[0], "tasks": tasks, "distractor_slots": len(env.info.distractors),
                      "worlds": n, "episodes": len(group),
                      "env_build_s": round(time.time() - tb, 2), "batch_s": [], "env_steps": 0}
            timings.append(timing)
            # LIBERO-Plus layout tasks load their own init state: rows appended to their task's
            nxt = {t: int(rows.shape[0]) for t, (_, rows) in zip(tasks, task_scenes)}
            for s in group:
                if s.init_row is not None:
                    s.init_id, nxt[s.task] = nxt[s.task], nxt[s.task] + 1
            for b in range(0, len(group), n):
                batch = group[b:b + n]
                videos = {}
                for i in range(len(batch)):
                    if videos_left > 0:
                        name = batch[i].key.replace("/", "_")
                        videos[i] = _Video(out / "videos" / f"{name}.mp4")
                        videos_left -= 1
                tb, st = time.time(), {}
                recs = _run_batch(env, batch, policy, cfg, videos,
                                  batch_seed=_batch_seed(cfg.seed, suite, batch[0].task, b), stats=st)
                timing["batch_s"].append(round(time.time() - tb, 2))
                timing.setdefault("first_step_s", []).append(st.get("first_step_s"))
                timing["env_steps"] += int(sum(r["steps"] for r in recs)) + cfg.num_wait * len(recs)
                for v in videos.values():
                    v.close()
                write(recs)
                # each env's cost so far, for a run stopped mid-way (bench/eval_throughput.py's partial row)
                write_json_atomic(out / "timings.json", {"wall_s": round(time.time() - t0, 1), "timings": timings})
                n_succ += sum(r["success"] for r in recs)
                n_run += len(recs)
                bar.update(len(recs))
                el = time.time() - t0
                bar.set_postfix(success=f"{100 * n_succ / max(n_run, 1):.1f}%",
                                eps_per_s=f"{(n_run - n_run0) / max(el, 1e-9):.2f}")
            # free the env's device memory (MJX-warp buffers, the render context) before the next
            # group builds its own: it sits in reference cycles (its jitted methods), and JAX's and
            # Warp's pools reuse only what was freed (2026-12-23, H100: libero_goal's 500-world env
            # ran out of memory after libero_spatial's in one process). gc alone did not do it
            # (2026-12-24, the same OOM): MJX-warp's callables keep their captured CUDA graphs, with
            # the scratch memory they reserve, in a registry that outlives the env
            del env
            release_warp_graphs()
            gc.collect()
            for t in tasks:
                scenes.pop((suite, t, dist), None)
            unions.pop((suite, group_union(suite, tasks, gkey), dist), None)
    bar.close()
    records = list(_read_done(jsonl).values())
    keys = {s.key for s in specs}
    records = [r for r in records if r["key"] in keys]
    summary = summarize(records)
    summary["wall_seconds"] = round(time.time() - t0, 1)
    summary["timings"] = timings
    write_json_atomic(out / "results.json", {"run": meta, "summary": summary, "episodes": records})
    _plot(summary, out / "success.png")
    print(format_table(summary))
    return summary


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m mjx_envs.evaluation CONFIG.json  (one evaluate.py --jobs worker; "
                 "run evaluate.py instead)")
    sys.exit(_worker_main(sys.argv[1]))
