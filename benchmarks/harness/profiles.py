"""Benchmark profiles: which tasks, methods, seeds, how long to train and how much to evaluate.

``tiny``   the test suite's end-to-end run (1 task, a trained pair + one inference-time ablation,
           2 training steps, 1 short episode per evaluation). Numbers are meaningless.
``tiny-adroit``  the same on Adroit door (a 2-episode, 20-step MPPI dataset; GeoDiff on joint
           actions through forward kinematics). Numbers are meaningless.
``quick``  GeoDiff vs the DP3-style baseline (and GeoDiff without physics-aware selection, on the
           same weights) on pick-place, long enough to separate them, within 60 minutes on an
           idle 2-core CPU machine (measured: 29 min; ``QUICK_SIZING``). ~250 epochs instead of
           the paper's 1000, 1 training seed; labelled as such.
``smoke``  every method (DP included) on 2 tasks within 60 minutes (measured: 34 min), but only
           ~11-19 epochs: a check of the whole protocol, whose success rates are all 0 here.
``depth``  GeoDiff from the ``quick`` pick-place demos stored as clouds vs the same demos stored as
           raw depth frames + calibration (issue 13), ``quick``'s training and evaluation sizes.
``table3`` / ``table4``  the paper's Table III Meta-World tasks / Table IV's physics variants at CPU scale.
``recipe`` issue 25's recipe study (levers screened on pick-place, the recipe on three tasks).
``spread`` issue 26's screen of candidate spread: the recipe with epsilon prediction on pick-place.
``table3_v2`` issue 43's Table III under the recipe at 300 epochs (ten tasks, seeds 0 / 1).
``table4_v2`` issue 45's Table IV on layouts with an obstacle (``eval_env_kwargs``), table3_v2's runs.
``fig4_v2``   issue 43's convergence curve: pick-place to 1000 epochs, held-out success every ~100.
``adroit`` GeoDiff vs DP3-style on Adroit door, hammer and pen with the recipe (issue 27).
``paper``  the paper's settings for a GPU machine: the ten Meta-World and three Adroit tasks of
           Table III, 10 demos (best 10 of 50), 1000 epochs at batch 128, the 512-1024-2048
           U-Net, 3 training seeds, 50 held-out episodes per task and seed, each benchmark's own
           horizon (Meta-World 500 steps, Adroit 200).

Task names: Meta-World v3 names, and ``adroit-door`` / ``adroit-hammer`` / ``adroit-pen``
(``benchmarks.harness.suites``). Episode lengths and demo caps are clipped to the suite's horizon.

Every profile evaluates the final checkpoint on held-out layouts (seeds from ``eval_seed``, which
no demo used: demos draw from ``[0, candidate_factor * demos)``) and on the demos' own layouts
(the kept seeds in ``meta/geodiff.json``), and intermediate checkpoints (``checkpoints`` evenly
spaced ones, the last being the final) on the first ``convergence_episodes`` held-out seeds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from benchmarks.harness.methods import OBSTACLE_METHODS
from lerobot_geodiff.envs.metaworld_pc import HIDDEN_GOAL_TASKS

TABLE_III_METAWORLD_TASKS = (
    "pick-place-v3",
    "shelf-place-v3",
    "pick-out-of-hole-v3",
    "sweep-into-v3",
    "handle-pull-v3",
    "push-wall-v3",
    "stick-pull-v3",
    "hand-insert-v3",
    "soccer-v3",
    "bin-picking-v3",
)
TABLE_III_ADROIT_TASKS = ("adroit-door", "adroit-hammer", "adroit-pen")
TABLE_III_TASKS = TABLE_III_METAWORLD_TASKS + TABLE_III_ADROIT_TASKS
ALL_METHODS = ("geodiff", "dp", "dp3", "proprio_only", "wo_cluster", "wo_physics_selection", "wo_physics_loss")
# Env fields the dataset (task, cloud size, camera, goal recording) or the method (pixels, depth) fix:
# not for ``Profile.eval_env_kwargs``.
DATASET_ENV_FIELDS = frozenset({"task", "num_points", "use_pixels", "episode_length", "goal_observable", "geometry_obs",
                                "camera_names", "depth_height", "depth_width", "image_height", "image_width"})


@dataclass(frozen=True)
class Profile:
    """Benchmark settings (all methods get the same ones).

    Attributes:
        name, label: identifier and the caption printed above every table.
        tasks, methods, train_seeds: what is run (``lerobot-train --seed``).
        demos, candidate_factor, demo_max_steps, num_points: dataset generation
            (``datasets_scripts/make_metaworld_dataset.py`` / ``make_adroit_dataset.py``: best
            ``demos`` of ``candidate_factor * demos`` expert rollouts, ``num_points`` per cloud).
        dataset_args: per suite (``metaworld`` / ``adroit``), extra fields of the generator's
            config dataclass (its command-line flags, :meth:`Suite.dataset_command`), e.g.
            ``{"adroit": {"mppi.num_samples": 8, "require_success": False}}``; part of the
            dataset's cache name.
        batch_size: training batch.
        steps / epochs: training length; ``epochs`` (passes over the dataset's frames) wins when
            set, giving ``ceil(epochs * frames / batch_size)`` steps per task.
        checkpoints: evenly spaced checkpoints (``lerobot-train --save_freq``), the last is final.
        eval_seed: first held-out layout seed.
        eval_episodes: held-out episodes of the final checkpoint per (method, task, seed).
        demo_episodes: episodes on the demos' own layouts (at most ``demos``).
        convergence_episodes: held-out episodes per intermediate checkpoint (a prefix of the
            final evaluation's seeds, so the final point is read from it).
        convergence_tasks, convergence_methods: where intermediate checkpoints are evaluated
            (None = everywhere; the paper's Fig. 4 shows pick-place and Adroit door (and DexArt
            faucet) for DP, DP3 and GeoDiff).
        episode_length: env steps before truncation.
        device: ``--policy.device`` for training and evaluation.
        num_workers: ``lerobot-train --num_workers``.
        eval_jobs: evaluation processes run in parallel.
        train_jobs: ``lerobot-train`` processes run in parallel, each with the cores / train_jobs
            threads (1: one at a time with torch's default threads). Not part of a run's key.
        warmup_steps: ``--policy.scheduler_warmup_steps`` (LeRobot's 500 exceeds short runs).
        policy_overrides: ``--policy.*`` for every method; ``type_overrides``: per policy type.
        method_tasks: method -> the only tasks it runs on (methods not named run on every task).
        task_seeds: task -> its training seeds (tasks not named use ``train_seeds``).
        method_seeds: method -> the only seeds it trains with (of its task's; methods not named: all),
            or a task -> seeds mapping (tasks not named in it: all of the task's).
        sizing: how the profile was sized (measurements and arithmetic), copied into results.json.
        obstacle_model: the obstacle model (``runner.OBSTACLE_MODEL_VERSION``) a closed study's
            physics-loss runs were trained with, when it predates the checkout's: they plan under
            their recorded keys (their records render), and a missing one is refused instead of
            trained (this checkout would train today's model under the old key). None: today's.
        target_rule: likewise the target rule (``geometry.TARGET_RULE_VERSION``) a closed study's
            gripper demos were recorded under: its dataset names stay (its records render), and
            recording new demos under them is refused. None: today's (``-t<version>`` in the names
            from version 2).
        eval_env_kwargs: task -> env fields every evaluation on that task adds to the dataset's
            (``lerobot-eval --env.<field>=...``), e.g. ``{"pick-place-v3": {"obstacle": "post"}}``
            (``metaworld_pc``'s obstacle, issue 45). Training never sees them. They are in the
            evaluation's key (``env``) and file name (``runner.eval_tag``), so such evaluations
            never share a record with the plain ones, even in one output; a task not named is
            evaluated as recorded.
        record_selection: methods whose final held-out evaluation also records its first episode's
            candidates (the candidate-spread column), beyond ``Method.records_selection``; part of
            those evaluations' keys.
    """

    name: str
    label: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...] = ALL_METHODS
    train_seeds: tuple[int, ...] = (0,)
    demos: int = 10
    candidate_factor: int = 5
    demo_max_steps: int = 500
    num_points: int = 512
    dataset_args: dict[str, dict[str, Any]] = field(default_factory=dict)
    batch_size: int = 64
    steps: int | None = None
    epochs: int | None = None
    checkpoints: int = 4
    eval_seed: int = 100_000
    eval_episodes: int = 50
    demo_episodes: int = 10
    convergence_episodes: int = 20
    convergence_tasks: tuple[str, ...] | None = None
    convergence_methods: tuple[str, ...] | None = None
    episode_length: int = 500
    device: str = "cpu"
    num_workers: int = 2
    eval_jobs: int = 1
    train_jobs: int = 1
    warmup_steps: int = 500
    log_freq: int = 100
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    type_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    method_tasks: dict[str, tuple[str, ...]] = field(default_factory=dict)
    task_seeds: dict[str, tuple[int, ...]] = field(default_factory=dict)
    method_seeds: dict[str, tuple[int, ...] | dict[str, tuple[int, ...]]] = field(default_factory=dict)
    sizing: str = ""
    obstacle_model: int | None = None
    target_rule: int | None = None
    eval_env_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    record_selection: tuple[str, ...] = ()

    def __post_init__(self):
        if (self.steps is None) == (self.epochs is None):
            raise ValueError(f"profile {self.name}: set exactly one of steps / epochs")
        if not self.tasks or not self.methods or not self.train_seeds:
            raise ValueError(f"profile {self.name}: tasks, methods and train_seeds must be non-empty")
        if self.demo_episodes > self.demos:
            raise ValueError(f"profile {self.name}: demo_episodes {self.demo_episodes} > demos {self.demos}")
        if self.convergence_episodes > self.eval_episodes:
            raise ValueError(f"profile {self.name}: convergence_episodes must be <= eval_episodes")
        if self.checkpoints < 1:
            raise ValueError(f"profile {self.name}: checkpoints must be >= 1")
        if self.eval_jobs < 1 or self.train_jobs < 1:
            raise ValueError(f"profile {self.name}: eval_jobs and train_jobs must be >= 1")
        for task, kwargs in self.eval_env_kwargs.items():
            fixed = sorted(set(kwargs) & DATASET_ENV_FIELDS)
            if fixed:
                raise ValueError(f"profile {self.name}: eval_env_kwargs[{task!r}] sets {fixed}, which the dataset "
                                 "and the method fix")

    def eval_env(self, task: str) -> dict[str, Any]:
        """The env fields ``task``'s evaluations add (``eval_env_kwargs``; {} for none)."""
        return dict(self.eval_env_kwargs.get(task, {}))

    @property
    def obstacles(self) -> dict[str, str]:
        """task -> the obstacle kind its evaluations add (``eval_env_kwargs``' ``obstacle``)."""
        return {task: kw["obstacle"] for task, kw in self.eval_env_kwargs.items() if kw.get("obstacle")}

    def seeds_for(self, task: str, method: str | None = None) -> tuple[int, ...]:
        """Training seeds of ``task``: ``task_seeds[task]`` when given, else ``train_seeds``; for
        ``method``, only those also in ``method_seeds[method]`` when it is named there."""
        seeds = tuple(self.task_seeds.get(task, self.train_seeds))
        allowed = self.method_seeds.get(method, seeds)
        if isinstance(allowed, dict):
            allowed = allowed.get(task, seeds)
        return tuple(s for s in seeds if s in allowed)

    def runs_on(self, method: str, task: str) -> bool:
        """Whether ``method`` runs on ``task`` (``method_tasks`` restricts a method to some tasks)."""
        return method not in self.method_tasks or task in self.method_tasks[method]

    def wants_convergence(self, task: str, method: str) -> bool:
        return (self.convergence_tasks is None or task in self.convergence_tasks) and (
            self.convergence_methods is None or method in self.convergence_methods)

    def train_steps(self, num_frames: int) -> int:
        if self.steps is not None:
            return int(self.steps)
        return max(1, math.ceil(self.epochs * num_frames / self.batch_size))

    def save_freq(self, steps: int) -> int:
        return max(1, math.ceil(steps / self.checkpoints))

    def checkpoint_steps(self, steps: int) -> list[int]:
        """The steps lerobot-train saves with ``save_freq`` (multiples, plus the last step)."""
        freq = self.save_freq(steps)
        out = list(range(freq, steps + 1, freq))
        if not out or out[-1] != steps:
            out.append(steps)
        return out

    def replace(self, **changes) -> Profile:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


TINY = Profile(
    name="tiny",
    label="tiny (test-suite smoke run: 2 training steps, 1 episode of 20 steps; numbers are meaningless)",
    tasks=("pick-place-v3",),
    methods=("geodiff", "dp", "wo_physics_selection"),
    demos=2,
    candidate_factor=2,
    demo_max_steps=120,
    num_points=64,
    batch_size=4,
    steps=2,
    checkpoints=2,
    eval_episodes=1,
    demo_episodes=1,
    convergence_episodes=1,
    episode_length=20,
    num_workers=0,
    eval_jobs=2,
    train_jobs=2,
    warmup_steps=1,
    log_freq=1,
    type_overrides={
        "geodiff": {"down_dims": [16, 32], "diffusion_step_embed_dim": 16, "pointcloud_encoder_dims": [16, 32],
                    "pointcloud_feature_dim": 16},
        "diffusion": {"down_dims": [16, 32], "diffusion_step_embed_dim": 16},
    },
)

TINY_ADROIT = TINY.replace(
    name="tiny-adroit",
    label="tiny-adroit (test-suite smoke run on Adroit door: 2 unfiltered 20-step MPPI demos, 2 training steps, "
    "1 episode of 20 steps; numbers are meaningless)",
    tasks=("adroit-door",),
    candidate_factor=1,
    demo_max_steps=20,
    # A small, unfiltered planner: the test checks the plumbing, not the expert (benchmarks/bench_adroit.py).
    dataset_args={"adroit": {"mppi.num_samples": 8, "mppi.horizon": 8, "expert_retries": 0, "require_success": False}},
)

SESSION_SIZING = """What a training step costs since issue 42, for sizing a profile's parts (measured 2026-12-25 at
457a77d, ``python benchmarks/bench_speed.py --rounds 2 --steps 40 --warmup 8 --side-by-side``,
docs/benchmarks.md "Speed"; the earlier sizing notes below were measured at ~0.75 CPU-s a step).

- GeoDiff and DP3-style at the recipe, batch 64: 0.34-0.35 s a step on one thread, 0.31-0.37 s on
  two; two runs side by side, one thread each: 0.34-0.35 s a step each. Plan with 0.40 s (the
  machine drifts +-20 % between runs).
- Epochs an hour for one run at 0.40 s (10 demos): pick-place (518 frames) 1112, shelf-place
  (893) 645, the largest Table III task (pick-out-of-hole, 1142) 504.
- One three-hour session leaves ~120 min of training (set-up, evaluations and the closing test
  run taken out): two side-by-side runs of ~18,000 steps each. On pick-place that is 2 x 2224
  epochs, on shelf-place 2 x 1290.
"""

SMOKE_SIZING = """Sizing of ``smoke`` (to fit 60 minutes on an idle 2-core CPU machine).

Measured on the 2-core development machine while other jobs loaded it (load average 4-5, so wall
times read slow; CPU seconds carry over), with the datasets these tasks produce (10 demos:
pick-place 518 frames, shelf-place 893 frames):

- data: 10 demos from 50 scripted rollouts, clouds + RGB: ~30 CPU-s (pick-place) to ~45 CPU-s
  (shelf-place).
- lerobot-train start-up: ~11 CPU-s per run (fork dataloader workers; spawn added ~20 CPU-s).
- one training step at batch 32 (``num_workers=0`` so that every CPU second is counted; dataset
  reads through ``lerobot_geodiff.patches``'s cached column view): GeoDiff family
  ~0.45 CPU-s (U-Net 64-128-256, cloud encoder, physics loss, ~6 ms of loading per sample),
  LeRobot ``diffusion`` ~1.6 CPU-s (ResNet-18 on two 76x76 crops per sample). With 2 fork
  workers on 2 idle cores: ~0.3 s and ~0.85 s wall per step.
  -> 5 GeoDiff-family runs x 2 tasks x 300 steps x 0.3 s + 2 DP runs x 300 x 0.85 s
     + 12 start-ups x 15 s ~ 1600 s (27 min).
- evaluation: ~40 ms per env step all-in for the GeoDiff family (depth render + unproject +
  512-point FPS, DBSCAN every step, a DDIM-10 N = 5 decision of ~170 ms every 8 steps; measured
  2 x 100-step episodes in 9.6 s including loading), similar for DP (RGB render every step,
  ResNet + DDIM-10 at decisions). An unsuccessful episode runs all 150 steps: ~6 s.
  -> per (variant, task) 10 held-out + 5 demo-layout + 5 at the intermediate checkpoint = 20
     episodes ~ 120 s + ~10 s job start; 7 variants (w/o physics selection needs no training)
     x 2 tasks ~ 1800 CPU-s, ~15 min wall with ``eval_jobs=2``.
- total ~45 min including data, leaving ~15 min for a slower machine or longer episodes.

Measured on 2026-12-15 (idle 2-core machine): 33.5 min in all (data 1 min, 12 training runs
22 min -- DP 297 s, the GeoDiff family 65-84 s each --, 42 evaluations 10 min). No method
succeeded on any episode at this length.

The episode cap of 150 steps is ~1.7x the longest expert demo of these tasks (shelf-place ~89
steps, pick-place ~52; Meta-World's own horizon is 500).
"""

SMOKE = Profile(
    name="smoke",
    label=(
        "smoke (CPU protocol check: all methods, 300 steps at batch 32, i.e. ~11-19 epochs instead of the "
        "paper's 1000; 10 held-out + 5 demo-layout episodes of at most 150 steps; 1 training seed) -- "
        "NOT comparable with the paper's numbers"
    ),
    tasks=("pick-place-v3", "shelf-place-v3"),
    methods=ALL_METHODS,
    train_seeds=(0,),
    demos=10,
    batch_size=32,
    steps=300,
    checkpoints=2,
    eval_episodes=10,
    demo_episodes=5,
    convergence_episodes=5,
    episode_length=150,
    num_workers=2,
    eval_jobs=2,
    warmup_steps=30,
    log_freq=50,
    sizing=SMOKE_SIZING,
)

QUICK_SIZING = """Sizing of ``quick`` (to fit 60 minutes on an idle 2-core CPU machine), measured 2026-12-15.

- data: 10 pick-place demos of 50 scripted rollouts, clouds + RGB: 24 s.
- training, 2000 steps at batch 64 (~250 epochs of the 518 frames; the ``make demo`` setting,
  where GeoDiff reached 50 % of 10 held-out layouts through lerobot-eval): GeoDiff 813 s,
  DP3-style 768 s wall (0.38-0.41 s a step with 2 fork workers).
- evaluation: 3 variants x (20 held-out + 5 demo-layout + 5 at step 1000) episodes of <= 150
  steps, 2 jobs in parallel: 4 min.
- total 29.4 min. LeRobot's image ``diffusion`` is left out: its ResNet-18 step is ~4.5x the
  GeoDiff step (smoke: 297 s vs 84 s for 300 steps), so 2000 steps would add ~60 min; run
  ``--methods geodiff,dp3,dp,wo_physics_selection`` (~1.5 h) or the ``smoke`` profile for it.
"""

QUICK = SMOKE.replace(
    name="quick",
    label=(
        "quick (CPU scale: pick-place, 2000 steps at batch 64 = ~250 epochs instead of the paper's 1000; "
        "20 held-out + 5 demo-layout episodes of at most 150 steps; 1 training seed) -- "
        "NOT comparable with the paper's numbers"
    ),
    tasks=("pick-place-v3",),
    methods=("geodiff", "dp3", "wo_physics_selection"),
    batch_size=64,
    steps=2000,
    eval_episodes=20,
    sizing=QUICK_SIZING,
)

DEPTH_SIZING = """Sizing of ``depth`` (issue 13: GeoDiff from depth data vs from clouds; about 35 minutes on an
idle 2-core CPU machine: 1 + 14 + 15 + 3 min; not run yet, estimated from these measurements).

- data: the ``quick`` cloud dataset (10 of 50 pick-place demos with RGB, 24 s) and the same demos
  as 128 x 128 depth frames + calibration (``--geometry_obs=depth``, no RGB).
- training: 2 runs x 2000 steps at batch 64 (``quick``: 813 s for GeoDiff on clouds); the depth
  run's steps cost 1.08-1.10x the cloud run's (benchmarks/bench_depth_training.py, 200 steps of
  each on the same demos, two runs on 2026-12-16; first epoch 1.24-1.32x, cold cloud cache): ~900 s.
- depth data: 518 frames, 25.4 MB, 68 s to generate (the cloud dataset without RGB: 5.3 MB, 79 s).
- evaluation: 2 variants x (20 held-out + 5 demo-layout + 5 at step 1000) episodes of <= 150 steps,
  2 jobs in parallel: ~3 min (the depth variant adds the depth step, ~3 ms, to each ~40 ms step).
"""

DEPTH = SMOKE.replace(
    name="depth",
    label=(
        "depth (CPU scale, issue 13: GeoDiff trained on pick-place demos stored as clouds vs the same demos stored as "
        "raw depth frames + calibration; the quick profile's 2000 steps at batch 64, 20 held-out + 5 demo-layout "
        "episodes of at most 150 steps, 1 training seed) -- NOT comparable with the paper's numbers"
    ),
    tasks=("pick-place-v3",),
    methods=("geodiff", "geodiff_depth"),
    batch_size=64,
    steps=2000,
    eval_episodes=20,
    sizing=DEPTH_SIZING,
)

PAPER_SIZING = """Rough cost of ``paper`` (an estimate from the CPU measurements, not measured on a GPU).

Training: 1000 epochs at batch 128 are ceil(1000 * frames / 128) steps: 4047 (pick-place, 518
frames) to ~8900 (pick-out-of-hole, 1142 frames) per run; 6 trained methods x 13 tasks x 3
seeds = 234 runs (Adroit demos: 10 MPPI episodes of <= 200 steps, ~1,000-2,000 frames).
Loading costs ~6 ms per sample (0.8 CPU-s per batch, spread over 8 workers), so a GPU step is
data-bound near ~0.1 s: ~10-15 min per run, ~40-60 GPU-hours in all.
Adroit data: ~82 min for the three 10-of-50 sets on one core (extrapolated from
benchmarks/bench_adroit.py's MPPI cost, 0.11-0.26 s a step; not run).
Evaluation: 7 variants x 13 tasks x 3 seeds x (50 + 10) episodes + Fig. 4 (pick-place and
Adroit door, 3 methods, 9 intermediate checkpoints x 20 episodes) ~ 17,500 episodes of <= 500
steps at ~40 ms per step (env rendering and clustering are CPU work): <= 20 s each, ~90
CPU-hours, ~8 h with ``eval_jobs=12`` on 16 cores.
"""

PAPER = Profile(
    name="paper",
    label=(
        "paper (Table III Meta-World + Adroit tasks, 10 demos = best 10 of 50, 1000 epochs at batch 128, U-Net 512-1024-2048, "
        "3 training seeds, 50 held-out + 10 demo-layout episodes, 500-step episodes)"
    ),
    tasks=TABLE_III_TASKS,
    methods=ALL_METHODS,
    train_seeds=(0, 1, 2),
    demos=10,
    batch_size=128,
    epochs=1000,
    checkpoints=10,
    eval_episodes=50,
    demo_episodes=10,
    convergence_episodes=20,
    convergence_tasks=("pick-place-v3", "adroit-door"),
    convergence_methods=("dp", "dp3", "geodiff"),
    episode_length=500,
    device="cuda",
    num_workers=8,
    eval_jobs=12,
    warmup_steps=500,
    log_freq=200,
    policy_overrides={"down_dims": [512, 1024, 2048]},
    sizing=PAPER_SIZING,
)

TABLE3_SIZING = """Sizing of ``table3`` (~10 hours of a 2-core CPU machine in all, ~14 h on a slower one; run in parts; measured).

Runs: GeoDiff and DP3-style on the ten Table III Meta-World tasks with training seed 0, both again
with seed 1 on pick-place and shelf-place (24 trainings); LeRobot's image ``diffusion`` (DP) on
pick-place and shelf-place, seed 0 (2 trainings). 10 demos of 50 scripted rollouts per task.
Every training: 2000 steps at batch 64 (~110-250 epochs of the 10 demos' frames), checkpoints
every 500 steps.
Why 2000 steps, not 1000 (measured, commit d793a37, 2026-12-17): GeoDiff trained 1000 steps on
pick-place reached 1/20 and 0/20 held-out successes (seeds 0 and 1; 0/10 at steps 250 and 500;
final loss 0.140-0.142), while the 2000-step ``quick`` run on the same demos reached 10/20
(loss 0.089; the same code reproduces its episodes exactly). The 500-step checkpoints give the
curve on pick-place and shelf-place (10 held-out episodes each, GeoDiff and DP3-style, seeds 0
and 1) to say whether 2000 is where success stops improving.
- training (idle machine, 0 DataLoader workers, frame cache): 1000 steps took 325-422 s for
  GeoDiff and DP3-style (0.33 s a step + start-up and checkpoints), so ~12-14 min a 2000-step
  run, 24 runs ~5.2 h. DP's ResNet-18 run (measured 2026-12-17, commit 4cc7394, pick-place, alone
  with torch's 2 threads): 6094 s wall, 10726 CPU-s, update ~3 s a step (2.1-2.4 s in-process on
  an idle machine; 4.8-5.3 s with one thread), data 0.03 s a step with the dataset-read patches
  the harness asks for (4.9 s without them); its evaluation (20 + 5 episodes) 11 min. Shelf-place
  (commit 1fa6406, alone, 2 threads): 4173 s wall, 7583 CPU-s (1.8-2.9 s a step), evaluation 7.5 min.
  Two runs ~3 h one after the other; side by side with one thread each they would not be faster.
- evaluation: 20 held-out + 5 demo-layout episodes of Meta-World's 500 steps per (method, task,
  seed), 20-24 ms a step all-in (cloud render + decisions every 8 steps), a failed episode ~10 s:
  <= 4.5 min per (method, task, seed), 26 ~ 1.9 CPU-h, ~1 h with 2 jobs in parallel; the
  convergence curve adds ~0.3 h.
- measured again on 2026-12-17 (runs at 47d23e0, another 2-core machine, slower: a DP3-style
  2000-step run took 1144 s wall / 1581 CPU-s idle there vs 781 / 1226 s here before): the
  pick-place part (both methods, seed 0, with the convergence checkpoints) took 61 min: data
  38 s, GeoDiff training 1461 s (beside a test run), DP3-style 1144 s, evaluations 14 min (two
  parallel jobs of 20 + 5 + 30 episodes). On such a machine a task without convergence is
  ~45-50 min and the whole profile ~14 h.
- training two runs at once (``train_jobs=2``, one thread each; from handle-pull's part on, commit
  6a1fcab and later; the earlier runs trained one at a time with torch's default 2 threads): alone,
  a run kept 1.0-1.3 cores busy (CPU s / wall s: GeoDiff 1226-1481 / 1134-1461, DP3-style
  1290-1581 / 882-1144), so the two methods of a part train side by side. Measured: handle-pull's
  two runs side by side took 1181 s (GeoDiff, 1156 CPU-s) and 1131 s (DP3-style, 1101 CPU-s),
  the training stage 1181 s, against 1230 + 921 = 2151 s for sweep-into's two runs one after the
  other on the same machine an hour earlier (0.55x; every run is 2000 steps at batch 64).
- parts with the trainings side by side, measured on 2026-12-17 (the 2-core machine, nothing else
  running): hand-insert 30 min, soccer 26, bin-picking 26 (runs 982-1183 s each, two
  evaluations of 25 episodes in parallel ~7-9 min); seed 1 with the convergence checkpoints
  (2 x 55 episodes): pick-place 31 min, shelf-place 35.
Parts (each resumes from the run cache; one output directory; ``--stages report`` may run beside
a running part and names what is not run yet). On machines that do not keep the output between
sessions, each part imports the committed records first and exports its own after
(``benchmarks/harness/records.py``; R = ``--output results/table3 --import-records
benchmarks/results/table3/records --export-records benchmarks/results/table3/records``); a part
whose runs and evaluations are all in the records does nothing::

    python benchmarks/run_benchmark.py --profile table3 R --tasks pick-place-v3 --methods geodiff,dp3 --seeds 0
    # ... one such part per task: shelf-place, pick-out-of-hole, sweep-into, handle-pull, push-wall,
    #     stick-pull, hand-insert, soccer, bin-picking (~28 min each on the 2-core machine, trainings side by side)
    python benchmarks/run_benchmark.py --profile table3 R --tasks pick-place-v3,shelf-place-v3 --methods geodiff,dp3 --seeds 1
    python benchmarks/run_benchmark.py --profile table3 R --tasks pick-place-v3 --methods dp --seeds 0    # ~1.9 h (measured: 6094 s training + 11 min evaluation)
    python benchmarks/run_benchmark.py --profile table3 R --tasks shelf-place-v3 --methods dp --seeds 0   # ~1.3 h (measured: 4620 s for the part)
    python benchmarks/run_benchmark.py --profile table3 R --stages report   # the table over every part
"""

TABLE3 = Profile(
    name="table3",
    label=(
        "table3 (CPU scale, the paper's ten Table III Meta-World tasks: GeoDiff vs DP3-style on all ten, LeRobot's image "
        "DP on pick-place and shelf-place; 10 demos, 2000 steps at batch 64 (~110-250 epochs instead of the paper's 1000); "
        "20 held-out + 5 demo-layout episodes of 500 steps per training seed; seed 0 everywhere, seed 1 on pick-place "
        "and shelf-place) -- NOT comparable with the paper's numbers"
    ),
    tasks=TABLE_III_METAWORLD_TASKS,
    methods=("geodiff", "dp3", "dp"),
    train_seeds=(0,),
    task_seeds={"pick-place-v3": (0, 1), "shelf-place-v3": (0, 1)},
    method_tasks={"dp": ("pick-place-v3", "shelf-place-v3")},
    method_seeds={"dp": (0,)},  # a DP ResNet-18 run takes ~9x the CPU time of a GeoDiff run (TABLE3_SIZING)
    demos=10,
    batch_size=64,
    steps=2000,  # 1000 steps do not learn pick-place (TABLE3_SIZING)
    checkpoints=4,
    eval_episodes=20,
    demo_episodes=5,
    convergence_episodes=10,
    convergence_tasks=("pick-place-v3", "shelf-place-v3"),
    convergence_methods=("geodiff", "dp3"),
    episode_length=500,
    num_workers=0,  # the frame cache (patches.py) makes 0 workers the fastest: 1.06x the in-process update
    eval_jobs=2,
    train_jobs=2,  # a run keeps ~1-1.3 of the 2 cores busy alone (TABLE3_SIZING)
    warmup_steps=30,
    log_freq=100,
    sizing=TABLE3_SIZING,
    target_rule=1,  # complete 2026-12-16: demos recorded before the closed claws' fixture rule
)

RECIPE_SIZING = """Sizing of ``recipe`` (issue 25).

Screening on pick-place: each lever is one method of ``methods.RECIPE_LEVERS`` trained like
table3's GeoDiff at the recipe before issue 25 (``geodiff_prerecipe``: 10 demos, 2000 steps at
batch 64, 30 warm-up steps, seed 0) with one setting changed. The final recipe (``geodiff.json`` /
``dp3_style.json``: clean-sample prediction, 500 warm-up steps; the goal given on pick-place, whose
goal the cloud does not show) as ``geodiff`` and ``dp3`` on pick-place (GeoDiff on two seeds),
shelf-place and hand-insert, the goal-blind pair on pick-place, and the final weights sampled with
DDIM 4 / 2. Two trainings run side by side (11-13 min a pair on the 2-core machine, then 10-15 min
of evaluations); each run gets 20 held-out and 10 demo-layout episodes at the final checkpoint and
10 held-out at step 1000 (the last two checkpoints). Parts, in the order they ran:

    nice -n 10 python benchmarks/run_benchmark.py --profile recipe --output results/recipe \
        --import-records benchmarks/results/recipe/records --export-records benchmarks/results/recipe/records \
        --methods geodiff_prerecipe,geodiff_sample      # then geodiff_ema; geodiff_goal;
                # geodiff_chunk8,geodiff_warmup500,geodiff_ddim4,geodiff_ddim2;
                # geodiff_goal_sample,geodiff_dp3cond (as geodiff before a44d63a: --tasks pick-place-v3 --seeds 0);
                # geodiff,dp3 (the same flags); geodiff --tasks shelf-place-v3,hand-insert-v3 --seeds 0;
                # geodiff,dp3 --tasks shelf-place-v3,hand-insert-v3 --seeds 0 (DP3-style's pair);
                # geodiff,wo_physics_loss,geodiff_recipe_ddim4,geodiff_recipe_ddim2 --train-jobs 3
                #   (GeoDiff seed 1 on pick-place, w/o physics loss on shelf-place / hand-insert);
                # geodiff_no_goal_loss,geodiff_no_cont_loss --tasks shelf-place-v3 --seeds 0;
                # (these GeoDiff runs are geodiff_eq16 since L_goal's demo reference, a2b1f9a:)
                # geodiff --seeds 0 --train-jobs 3 (the three tasks); then side by side, each in
                #   its own --output with results/recipe's datasets linked: geodiff --tasks
                #   pick-place-v3 --seeds 1; geodiff_goal_blind,dp3_goal_blind --tasks pick-place-v3 --seeds 0;
                #   wo_cluster --tasks hand-insert-v3 --seeds 0; then side by side geodiff --tasks hand-insert-v3
                #   --seeds 1 and geodiff_no_task_label; dp3 --tasks hand-insert-v3 --seeds 1

Three trainings side by side (``--train-jobs 3``) took 2205-2371 s each, the same wall time as a
pair (a run uses ~0.75 CPU-s a step, so a pair leaves a quarter of the 2 cores idle).
"""

_RECIPE_SCREENING = ("geodiff_prerecipe", "geodiff_sample", "geodiff_ema", "geodiff_warmup500", "geodiff_chunk8",
                     "geodiff_dp3cond", "geodiff_goal", "geodiff_ddim4", "geodiff_ddim2", "geodiff_goal_sample")
_RECIPE_PHYSICS_TERMS = ("geodiff_no_goal_loss", "geodiff_no_cont_loss")
_RECIPE_PICK_PLACE = ("geodiff_goal_blind", "dp3_goal_blind", "geodiff_recipe_ddim4", "geodiff_recipe_ddim2")
_RECIPE_METHODS = (*_RECIPE_SCREENING, "geodiff_eq16", "geodiff", "dp3", *_RECIPE_PICK_PLACE, "wo_physics_loss",
                   "wo_cluster", "geodiff_no_task_label", *_RECIPE_PHYSICS_TERMS)

# Trained and evaluated like table3's GeoDiff (10 demos, 2000 steps at batch 64, 20 held-out episodes
# of 500 steps); 10 demo-layout episodes and the step-1000 checkpoint added.
RECIPE = TABLE3.replace(
    name="recipe",
    label=(
        "recipe (issue 25: GeoDiff's recipe levers screened one at a time on pick-place, then the final recipe on "
        "pick-place, shelf-place and hand-insert, GeoDiff and DP3-style; 10 demos, 2000 steps at batch 64, seed 0 "
        "(GeoDiff on pick-place; GeoDiff, DP3-style on hand-insert: 0, 1); 20 held-out + 10 demo-layout episodes "
        "at the final checkpoint, 10 held-out at step 1000) -- CPU scale"
    ),
    tasks=("pick-place-v3", "shelf-place-v3", "hand-insert-v3"),
    methods=_RECIPE_METHODS,
    task_seeds={"pick-place-v3": (0, 1), "hand-insert-v3": (0, 1)},
    # The recipe without eqs. 12-17's physics terms where GeoDiff fits its demos worse than DP3-style
    # trained alike (shelf-place, hand-insert); table4 reuses these runs (same key).
    method_tasks={**{key: ("pick-place-v3",) for key in (*_RECIPE_SCREENING, *_RECIPE_PICK_PLACE)},
                  "wo_physics_loss": ("shelf-place-v3", "hand-insert-v3"),
                  # the other differences from DP3-style (fit 5/10 vs 9/10)
                  **{key: ("hand-insert-v3",) for key in ("wo_cluster", "geodiff_no_task_label")},
                  **{key: ("shelf-place-v3",) for key in _RECIPE_PHYSICS_TERMS}},
    # seed 1: GeoDiff on pick-place (and geodiff_eq16, the recipe's GeoDiff before L_goal's reference);
    # and GeoDiff and DP3-style on hand-insert (fits 5/10 and 9/10 at seed 0)
    method_seeds={**{key: (0,) for key in _RECIPE_METHODS if key not in ("geodiff", "geodiff_eq16")},
                  "geodiff_eq16": {"hand-insert-v3": (0,)}, "dp3": {"pick-place-v3": (0,)}},
    checkpoints=2,
    demo_episodes=10,
    convergence_tasks=None,
    convergence_methods=None,
    sizing=RECIPE_SIZING,
    obstacle_model=3,  # closed 2026-12-18 (issue 25): trained before the target's support was free
    target_rule=1,  # and before the closed claws' fixture rule (geometry.TARGET_RULE_VERSION 2)
)

TABLE4_SIZING = """Sizing of ``table4`` (issue 26: Table IV with the recipe of issue 25).

Every run is trained like ``recipe``'s GeoDiff (10 demos of 500-step scripted rollouts, 2000 steps
at batch 64, checkpoints at 1000 / 2000, 0 DataLoader workers, seed 0; the goal given on the tasks
whose goal the cloud does not show), with today's obstacle model (4: the target's support free) and
target rule (2: the closed claws' fixture rule, ``-t2`` dataset names), so its keys differ from the
recipe's runs (model 3, rule 1) and ``--reuse-runs results/recipe`` links none.
The variants w/o physics-aware selection and + guidance roll out GeoDiff's weights; w/o physics
loss trains its own.
- training: two runs side by side, one thread each, on the 2-core machine: 1.4-1.6 s a step, ~50 min
  a pair (2026-12-23, four GeoDiff runs in ~100 min).
- evaluation: 50 held-out episodes of <= 500 steps per (variant, task), so that contact collision
  rates 30 points apart have disjoint Wilson intervals; ~6-10 s an episode, 2 jobs in parallel:
  ~5 min per (variant, task).
Parts (R = ``--output results/table4 --import-records benchmarks/results/table4/records
--export-records benchmarks/results/table4/records``)::

    nice -n 10 python benchmarks/run_benchmark.py --profile table4 R --methods geodiff,wo_physics_selection --train-jobs 2 --eval-jobs 2
    nice -n 10 python benchmarks/run_benchmark.py --profile table4 R --methods wo_physics_loss,geodiff_guided,geodiff_guided_final --train-jobs 2 --eval-jobs 2
"""

TABLE4 = TABLE3.replace(
    name="table4",
    label=(
        "table4 (CPU scale, the paper's Table IV tasks with issue 25's recipe: GeoDiff with / without physics-aware "
        "selection, without the physics loss, and with sampling-time guidance; 10 demos, 2000 steps at batch 64, "
        "seed 0; 50 held-out episodes of 500 steps) -- NOT comparable with the paper's numbers"
    ),
    tasks=("pick-out-of-hole-v3", "hand-insert-v3", "shelf-place-v3", "handle-pull-v3"),
    methods=("geodiff", "wo_physics_selection", "wo_physics_loss", "geodiff_guided", "geodiff_guided_final"),
    task_seeds={},
    method_tasks={},
    method_seeds={},
    checkpoints=2,  # recipe's save_freq
    eval_episodes=50,
    demo_episodes=0,
    convergence_episodes=0,
    convergence_tasks=None,
    convergence_methods=None,
    sizing=TABLE4_SIZING,
    # Complete 2026-12-24 under rule 2 (-t2 names; ``spread`` and ``spread_long`` inherit the pin);
    # the 20-episode part recorded at rule 1 (8620493) renders with that commit's harness.
    target_rule=2,
)

TABLE4_T3_SIZING = """Sizing of ``table4_t3`` (issue 26: Table IV's GeoDiff / w/o selection again under target rule 3).

Target rule 3 (``geometry.TARGET_RULE_VERSION``: ``hold_distance`` 6 cm, residue points between the
claws hold a fixture off) names handle-pull's lifted handle where rule 2 took the grasp point and
kept the handle an obstacle (the model's false alarms: 98-100 % of episodes, agreement 0-2 %).
Training and evaluation as ``table4`` (``-t3`` demos, new keys): two runs side by side ~50 min a pair
on the 2-core machine, ~5-14 min per (variant, task) of 50 held-out episodes with 2 jobs. Measured
2026-12-24: handle-pull alone 1198 s of training, its two variants' 100 episodes 12.5 min of jobs.
Parts (R = ``--output results/table4_t3 --import-records benchmarks/results/table4_t3/records
--export-records benchmarks/results/table4_t3/records``)::

    nice -n 10 python benchmarks/run_benchmark.py --profile table4_t3 R --tasks handle-pull-v3,hand-insert-v3 --train-jobs 2 --eval-jobs 2
    nice -n 10 python benchmarks/run_benchmark.py --profile table4_t3 R --tasks pick-out-of-hole-v3,shelf-place-v3 --train-jobs 2 --eval-jobs 2
"""

TABLE4_T3 = TABLE4.replace(
    name="table4_t3",
    label=(
        "table4_t3 (CPU scale, Table IV's GeoDiff with / without physics-aware selection under target rule 3; "
        "10 demos, 2000 steps at batch 64, seed 0; 50 held-out episodes of 500 steps) -- NOT comparable with the "
        "paper's numbers"
    ),
    methods=("geodiff", "wo_physics_selection"),
    sizing=TABLE4_T3_SIZING,
    target_rule=3,  # complete 2026-12-24, before rule 4's fixture pieces
)

SPREAD_SIZING = """Sizing of ``spread`` (issue 26: can the candidates differ again?).

The recipe's N = 5 candidates are one (0.02-0.03 cm apart on pick-place,
``benchmarks/bench_candidate_spread.py``), so best-of-N has nothing to choose from. This screen
trains the recipe with epsilon prediction on pick-place (the one lever of the recipe that concerns
how noise maps to a chunk), with table4's training and today's obstacle model and target rule; the
report's candidate-spread column reads its first held-out episode.
- training: one run, 2000 steps at batch 64, ~30 min alone on the 2-core machine; pick-place and
  shelf-place side by side at one thread each 2098 / 2236 s (2026-12-24).
- evaluation: 20 held-out episodes of <= 500 steps and 10 on the demo layouts, as ``recipe``; at
  50 held-out episodes a variant took 3 min on pick-place and 7-14 min on shelf-place (two jobs).
Command::

    nice -n 10 python benchmarks/run_benchmark.py --profile spread --output results/spread \\
        --export-records benchmarks/results/spread/records --methods geodiff_epsilon

and, where the screen shows spread, on shelf-place (Table IV's task with contacts), with and
without physics-aware selection on the same weights at table4's 50 episodes::

    nice -n 10 python benchmarks/run_benchmark.py --profile spread --output results/spread \\
        --export-records benchmarks/results/spread/records --tasks shelf-place-v3 \\
        --methods geodiff_epsilon,epsilon_wo_selection,epsilon_margin2 --eval-episodes 50 --demo-episodes 0

(``epsilon_margin2``: the same weights selecting at a 2 cm margin.)
"""

SPREAD = TABLE4.replace(
    name="spread",
    label=(
        "spread (issue 26: the recipe with epsilon prediction against the recipe, pick-place, 10 demos, 2000 steps "
        "at batch 64, seed 0; 20 held-out + 10 demo-layout episodes) -- CPU scale"
    ),
    tasks=("pick-place-v3",),
    methods=("geodiff_epsilon", "epsilon_wo_selection", "geodiff"),
    eval_episodes=20,
    demo_episodes=10,
    sizing=SPREAD_SIZING,
)

SPREAD_LONG_SIZING = """Sizing of ``spread_long`` (issue 26: epsilon prediction trained three times as long).

``spread`` trained epsilon prediction for 2000 steps (143-247 epochs; DP3 trains 3000): its
candidates differ (2.2 cm) but its shelf-place policy fails (4 %). This part trains it for 6000
steps on shelf-place, Table IV's task with contacts, and evaluates the checkpoints at 2000 / 4000
steps on 20 held-out layouts and the final one on 50, with and without physics-aware selection on
the same weights.
- training: 2000 steps took 1303 s alone on the 2-core machine, so ~65 min; 6000 took 4176 s
  (2026-12-24, beside short diagnostics for its first 20 min).
- evaluation: 50 held-out episodes of <= 500 steps took 7-14 min a variant on shelf-place (two jobs);
  all 140 episodes of this part 20.9 min of jobs, two at a time.
Command::

    nice -n 10 python benchmarks/run_benchmark.py --profile spread_long \\
        --export-records benchmarks/results/spread_long/records --train-jobs 1 --eval-jobs 2
"""

SPREAD_LONG = SPREAD.replace(
    name="spread_long",
    label=(
        "spread_long (issue 26: the recipe with epsilon prediction, 6000 steps at batch 64, seed 0, shelf-place, 10 demos; "
        "50 held-out episodes at the final checkpoint, 20 at 2000 / 4000 steps) -- CPU scale"
    ),
    tasks=("shelf-place-v3",),
    methods=("geodiff_epsilon", "epsilon_wo_selection"),
    steps=6000,
    checkpoints=3,
    eval_episodes=50,
    demo_episodes=0,
    convergence_episodes=20,
    convergence_methods=("geodiff_epsilon",),
    sizing=SPREAD_LONG_SIZING,
)

ADROIT_SIZING = """Sizing of ``adroit`` (issue 27).

- data: 10 kept of 50 MPPI rollouts per task, clouds + RGB, 2 planner threads: door 12.1 min,
  hammer 23.8 min, pen 13.7 min (docs/figures.md; 787 / 897 / 283 frames).
- training: ``recipe``'s (2000 steps at batch 64, two runs side by side, ~37 min a pair on the 2-core
  machine): 163 / 143 / 452 epochs of door / hammer / pen; GeoDiff acts in joint space through the
  hand's forward kinematics (``data.adroit_dataset``), DP3-style on the same actions.
- evaluation: 20 held-out + 10 demo-layout episodes of Adroit's 200 steps at the final checkpoint,
  10 held-out at step 1000.
Parts (R = ``--output results/adroit --import-records benchmarks/results/adroit/records
--export-records benchmarks/results/adroit/records``)::

    nice -n 10 python benchmarks/run_benchmark.py --profile adroit R --tasks adroit-door
    nice -n 10 python benchmarks/run_benchmark.py --profile adroit R --tasks adroit-hammer,adroit-pen
"""

ADROIT = RECIPE.replace(
    name="adroit",
    label=(
        "adroit (issue 27: GeoDiff vs DP3-style on Adroit door, hammer and pen with issue 25's recipe; 10 MPPI demos "
        "(best 10 of 50), 2000 steps at batch 64, seed 0 (door: 0, 1); 20 held-out + 10 demo-layout episodes of 200 "
        "steps at the final checkpoint, 10 held-out at step 1000) -- CPU scale"
    ),
    tasks=TABLE_III_ADROIT_TASKS,
    methods=("geodiff", "dp3"),
    task_seeds={"adroit-door": (0, 1)},
    method_tasks={},
    method_seeds={},
    episode_length=200,
    # The table preset named (it is the generator's default since 2026-12-23): demos recorded with
    # the "policy" preset before (door, hammer) have another name and are not reused.
    dataset_args={"adroit": {"mppi.nthread": 2, "geometry_preset": "table"}},
    sizing=ADROIT_SIZING,
    obstacle_model=None,
    target_rule=None,  # no gripper opening: Adroit's demos do not depend on it
)

TABLE3_V2_SIZING = """Sizing of ``table3_v2`` (issue 43: Table III again under the recipe, at 300 epochs).

Runs: GeoDiff and DP3-style on the ten Table III Meta-World tasks, training seeds 0 and 1, the goal
given on the four hidden-goal tasks (``HIDDEN_GOAL_TASKS``); both goal-blind on those four with
seed 0 (DP3's own protocol); GeoDiff's weights sampled with DDIM 4 / 5 on pick-place and shelf-place
(issue 42's decision-time check, no training). 10 demos of 50 scripted rollouts, today's target
rule; 300 epochs of each task's demo frames at batch 64 (``ceil(300 * frames / 64)`` steps: 2429 on
pick-place's 518 frames, 5354 on pick-out-of-hole's 1142), one checkpoint (the final).
- training (``SESSION_SIZING``): two runs side by side at ~0.35-0.40 s a step each, so a task's
  four runs take 2 x steps x 0.4 s: 32 min on pick-place, 71 min on pick-out-of-hole; 40 + 8
  runs, 161,400 + ~24,000 steps, ~10 h paired in all: one or two tasks a session.
- evaluation at the final checkpoint: 25 held-out layouts (seeds from 100000) and the 10 demo
  layouts per run, Meta-World's 500 steps, two jobs in parallel (~6-10 s an episode).
- measured 2026-12-25 (5ff1c78), the pick-place part: 102 min in all (GeoDiff pair 62 min, DP3-style
  pair 28 min, 8 evaluations of 35 episodes 10 min); helper sessions' tests shared the cores, so
  steps took 0.7-2.7 s instead of 0.35-0.4 s: alone, plan ~45 min. Checkpoints do not outlive a
  session: ``table4_v2``'s part of a task runs in the session that trained it.
- measured 2026-12-25 (4ba9576), shelf-place's GeoDiff pair: 101 min beside table4_v2's pick-place
  part (two more trainings, then its evaluations; 1.1-1.7 s a step). Its DP3-style pair did not fit
  the session and runs with the next part (``--methods dp3``: ~28 min alone).
- measured 2026-12-25 (41a93ea), shelf-place's DP3-style pair alone: 32 min training (0.35-0.6 s a
  step), 7 min for its two runs' 35 episodes each.
- measured 2026-12-25 (6deb49d), sweep-into (2480 steps): 57 min alone; GeoDiff pair 35 min at
  0.77-0.80 s a step (twice pick-place's), DP3-style pair 16 min at 0.36-0.38 s, evaluations 4 min
  (short successful episodes). Size the other tasks' GeoDiff pairs at ~0.8 s a step until measured.
Parts (R = ``--output results/table3_v2 --import-records benchmarks/results/table3_v2/records
--export-records benchmarks/results/table3_v2/records``), each inside one session::

    nice -n 10 python benchmarks/run_benchmark.py --profile table3_v2 R --tasks pick-place-v3 --methods geodiff,dp3,geodiff_sampler_ddim4,geodiff_sampler_ddim5
    # ... one such part per task (--methods geodiff,dp3 where the samplers do not run), then
    nice -n 10 python benchmarks/run_benchmark.py --profile table3_v2 R --methods geodiff_goal_blind,dp3_goal_blind --tasks pick-place-v3
"""

_TABLE3_V2_SAMPLERS = ("geodiff_sampler_ddim4", "geodiff_sampler_ddim5")
_TABLE3_V2_BLIND = ("geodiff_goal_blind", "dp3_goal_blind")

TABLE3_V2 = Profile(
    name="table3_v2",
    label=(
        "table3_v2 (issue 43: the ten Table III Meta-World tasks under the recipe, GeoDiff vs DP3-style, the goal given "
        "on the four hidden-goal tasks; 10 demos, 300 epochs at batch 64 (the paper: 1000), training seeds 0 and 1; "
        "25 held-out + 10 demo-layout episodes of 500 steps at the final checkpoint) -- CPU scale"
    ),
    tasks=TABLE_III_METAWORLD_TASKS,
    methods=("geodiff", "dp3", *_TABLE3_V2_BLIND, *_TABLE3_V2_SAMPLERS, "geodiff_crop"),
    train_seeds=(0, 1),
    method_tasks={**{key: tuple(sorted(HIDDEN_GOAL_TASKS, key=TABLE_III_METAWORLD_TASKS.index)) for key in _TABLE3_V2_BLIND},
                  **{key: ("pick-place-v3", "shelf-place-v3") for key in _TABLE3_V2_SAMPLERS},
                  "geodiff_crop": ("pick-place-v3",)},  # table4_v2's encoder crop, on layouts without the bar
    method_seeds={**{key: (0,) for key in _TABLE3_V2_BLIND}, "geodiff_crop": (0,)},
    demos=10,
    batch_size=64,
    epochs=300,
    checkpoints=1,
    eval_episodes=25,
    demo_episodes=10,
    convergence_episodes=0,
    episode_length=500,
    num_workers=0,  # the frame cache (patches.py) makes 0 workers the fastest
    eval_jobs=2,
    train_jobs=2,  # two runs side by side, one thread each (SESSION_SIZING)
    warmup_steps=500,
    log_freq=100,
    sizing=TABLE3_V2_SIZING,
)

TABLE4_V2_SIZING = """Sizing of ``table4_v2`` (issue 45: Table IV again, on layouts with an obstacle no demo had).

Evaluation env: ``--env.obstacle=bar`` on both tasks (``metaworld_pc``'s obstacle, placed per layout
on the expert's path: pick-place 70 % of the way to the goal, shelf-place in front of the shelf; the
expert touches it on 100 / 84 % of 25 held-out layouts, a scripted detour on none,
``benchmarks/bench_obstacle.py``). Pick-place's post (part 1, 2026-12-25, records kept) stood where
the policies grasp. The two Table IV tasks with an obstacle layout of their own
(``OBSTACLE_LAYOUTS``; push-wall has none, and its wall is already in every demo).
Training, seed 0 (10 demos, 300 epochs at batch 64, one checkpoint):
- ``table3_v2``'s GeoDiff and DP3-style (same keys: ``--reuse-runs`` links its runs, same weights),
  and the epsilon-prediction GeoDiff;
- GeoDiff and DP3-style on the distractor demos (``geodiff_distractor``, ``dp3_distractor``: the same
  demos recorded with a ghost bar in their clouds, the goal given on both tasks);
  2429 steps on pick-place, ~4190 on shelf-place's ~893 frames: a pair side by side at ~0.4 s a
  step alone, ~16 / ~28 min (``SESSION_SIZING``);
- GeoDiff on box-augmented clouds (``geodiff_boxaug``: ``cloud_augmentation``, F without the
  other-cluster slots, the goal given).
Variants (``methods.py``): on table3_v2's weights GeoDiff (selection), + guidance (last step too),
guidance w/o selection, w/o either, DP3-style, the goal ring (pick-place: it needs the goal input),
epsilon, and on pick-place the same with F's other-cluster slots off (``slotfree_*``); on the
distractor weights and on the box-augmented ones the goal ring + guidance, the goal ring, plain
selection, guidance alone, w/o either (and DP3-style on the distractor demos).
Evaluation: 25 held-out layouts (seeds 100000-100024, ``table3_v2``'s) of <= 500 steps, no demo
layouts; the first held-out episode of every variant with selection records its candidates (the
spread column). ~6-10 s an episode, the guided ones ~2.2x a decision, two jobs in parallel: ~4 min
per (variant, task), ~8 for the guided ones; data ~3 min a recording.
Parts, each in the session that has ``table3_v2``'s runs of its task (GeoDiff, DP3-style, seed 0) in
``results/table3_v2`` (R = ``--output results/table4_v2 --reuse-runs results/table3_v2
--import-records benchmarks/results/table4_v2/records --export-records benchmarks/results/table4_v2/records``)::

    nice -n 10 python benchmarks/run_benchmark.py --profile table4_v2 R --tasks pick-place-v3 --methods geodiff,wo_physics_selection,dp3,geodiff_ring,geodiff_distractor,distractor_ring,distractor_ring_guided,distractor_wo_selection,distractor_guided_only,dp3_distractor --train-jobs 2 --eval-jobs 2
    nice -n 10 python benchmarks/run_benchmark.py --profile table4_v2 R --tasks shelf-place-v3 --methods geodiff,wo_physics_selection,dp3,geodiff_distractor,distractor_ring,distractor_ring_guided,distractor_wo_selection,distractor_guided_only,dp3_distractor --train-jobs 2 --eval-jobs 2
    nice -n 10 python benchmarks/run_benchmark.py --profile table4_v2 R --methods geodiff_guided_final,geodiff_epsilon --train-jobs 2 --eval-jobs 2
    # part 3 (2026-12-25): F without the other-cluster slots on table3_v2's weights (~22 min), then
    # GeoDiff trained on box-augmented clouds (one run at 2 threads, 0.29 s a step: ~12 min, then ~20 min of evaluations)
    nice -n 10 python benchmarks/run_benchmark.py --profile table4_v2 R --tasks pick-place-v3 --methods slotfree_ring_guided,slotfree_wo_selection,slotfree_ring,slotfree_guided_only,slotfree --eval-jobs 2
    nice -n 10 python benchmarks/run_benchmark.py --profile table4_v2 R --tasks pick-place-v3 --methods geodiff_boxaug,boxaug_ring_guided,boxaug_wo_selection,boxaug_ring,boxaug_guided_only --train-jobs 1 --eval-jobs 2
    # part 4: GeoDiff whose point encoder sees the cloud only within 8 cm of the hand and c_target
    # (geodiff_crop): trained and evaluated without the bar in table3_v2 (one run at 2 threads), then here
    nice -n 10 python benchmarks/run_benchmark.py --profile table3_v2 --output results/table3_v2 ... --tasks pick-place-v3 --methods geodiff_crop --train-jobs 1 --eval-jobs 2
    nice -n 10 python benchmarks/run_benchmark.py --profile table4_v2 R --tasks pick-place-v3 --methods geodiff_crop,crop_ring_guided,crop_wo_selection,crop_ring,crop_guided_only --eval-jobs 2
    nice -n 10 python benchmarks/run_benchmark.py --profile table4_v2 R --stages report
"""

# Issue 45 items 2-3: table3_v2's training (same keys), its seed 0 on two tasks, evaluated with an
# obstacle; the distractor-trained pair trains here.
_TABLE4_V2_METHODS = OBSTACLE_METHODS

TABLE4_V2 = TABLE3_V2.replace(
    name="table4_v2",
    label=(
        "table4_v2 (issue 45: Table IV on layouts with an obstacle no demo had, a bar on pick-place and shelf-place; "
        "GeoDiff with / without selection, guidance and the goal ring, DP3-style and GeoDiff predicting epsilon, on "
        "table3_v2's training and on distractor demos, seed 0 (10 demos, 300 epochs at batch 64); 25 held-out episodes "
        "of 500 steps) -- CPU scale"
    ),
    tasks=("pick-place-v3", "shelf-place-v3"),
    methods=_TABLE4_V2_METHODS,
    train_seeds=(0,),
    method_seeds={},
    eval_episodes=25,
    demo_episodes=0,
    convergence_episodes=0,
    # the goal ring needs a goal input; the slot-free F equals training's only where no demo frame
    # filled a slot (pick-place; shelf-place's shelf fills slot 0 of every frame)
    method_tasks={key: ("pick-place-v3",) for key in ("geodiff_ring", "slotfree", "slotfree_ring", "slotfree_ring_guided",
                                                      "slotfree_wo_selection", "slotfree_guided_only")},
    eval_env_kwargs={"pick-place-v3": {"obstacle": "bar"}, "shelf-place-v3": {"obstacle": "bar"}},
    record_selection=("geodiff_guided_final", "geodiff_ring", "geodiff_distractor", "distractor_ring", "distractor_ring_guided",
                      "slotfree", "slotfree_ring", "slotfree_ring_guided", "geodiff_boxaug", "boxaug_ring",
                      "boxaug_ring_guided", "geodiff_clutteraug", "clutteraug_ring", "clutteraug_ring_guided",
                      "geodiff_crop", "crop_ring", "crop_ring_guided"),
    sizing=TABLE4_V2_SIZING,
)

FIG4_V2_SIZING = """Sizing of ``fig4_v2`` (issue 43 item 2: the paper's Fig. 4 under the recipe).

Pick-place, GeoDiff and DP3-style, training seed 0, ``table3_v2``'s recipe and demos (10 of 50,
the goal given), trained to 1000 epochs at batch 64 (8094 steps on 518 frames) with ten evenly
spaced checkpoints (every ~100 epochs; one run each, so the 300-epoch checkpoint is not
``table3_v2``'s 300-epoch run, whose cosine schedule ends there). Held-out success on the first 20
held-out layouts at every checkpoint, and at the final one also the 10 demo layouts.
- training: the pair side by side at ~0.4 s a step (``SESSION_SIZING``): ~54 min;
- evaluation: 9 x 2 x 20 + 2 x 30 = 420 episodes of <= 500 steps, two jobs: ~30 min;
- in all ~90 min: one session, training and evaluations together (checkpoints do not outlive it)::

    nice -n 10 python benchmarks/run_benchmark.py --profile fig4_v2 --output results/fig4_v2 --import-records benchmarks/results/fig4_v2/records --export-records benchmarks/results/fig4_v2/records
"""

FIG4_V2 = TABLE3_V2.replace(
    name="fig4_v2",
    label=(
        "fig4_v2 (issue 43: the convergence curve, pick-place, GeoDiff vs DP3-style under the recipe, the goal given; "
        "10 demos, 1000 epochs at batch 64, seed 0; 20 held-out episodes of 500 steps at every ~100 epochs, + 10 demo "
        "layouts at the final checkpoint) -- CPU scale"
    ),
    tasks=("pick-place-v3",),
    methods=("geodiff", "dp3"),
    train_seeds=(0,),
    method_tasks={},
    method_seeds={},
    epochs=1000,
    checkpoints=10,
    eval_episodes=20,
    demo_episodes=10,
    convergence_episodes=20,
    sizing=FIG4_V2_SIZING,
)

PROFILES: dict[str, Profile] = {
    p.name: p for p in (TINY, TINY_ADROIT, SMOKE, QUICK, TABLE4, TABLE4_T3, SPREAD, SPREAD_LONG, TABLE3, TABLE3_V2, TABLE4_V2, FIG4_V2,
                         DEPTH, PAPER, RECIPE, ADROIT)
}


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return PROFILES[name]
