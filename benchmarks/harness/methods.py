"""The benchmarked methods: what each trains (``configs/policy/<file>.json`` through
``lerobot-train --config_path``) and how it is evaluated.

Every method shares the temporal structure (n_obs_steps 2, horizon 16, n_action_steps 8), the
1-D U-Net widths (CPU size 64-128-256; the ``paper`` profile overrides them), 100 DDPM training
steps and a 10-step DDIM sampler at inference, the dataset, the optimiser preset of LeRobot's
``DiffusionConfig`` and the evaluation seeds; GeoDiff and DP3-style share the recipe of issue 25
(the U-Net predicts the clean sample, 500 warm-up steps, DP3's 64-128-256 encoder on both observed
clouds, the goal position given on the tasks of ``HIDDEN_GOAL_TASKS``). They differ only in what
they condition on and in the GeoDiff switches:

==========================  ==========================================================================
key                         definition
==========================  ==========================================================================
geodiff                     GeoDiff: state + DP3-style cloud encoder + geometric (cluster) features +
                            task label; N = 5 candidates with physics-aware selection (eqs. 6-11);
                            physics loss (eqs. 12-17).
dp                          LeRobot's built-in ``diffusion`` policy on the env's 84x84 RGB image
                            (``observation.image``, random 76x76 crop in training, centre crop at
                            eval; ResNet-18 from scratch with GroupNorm, no download) + state.
dp3                         DP3-style: the geodiff policy with use_clusters=false,
                            use_physics_selection=false, use_physics_loss=false, use_task_label=false,
                            num_candidates=1: point cloud + state, same U-Net, N = 1, L = L_recon.
proprio_only                Fig. 5 "Proprio-only": use_pointcloud=false (hence no clusters, no physics
                            selection or loss, which need the cloud): state + task label.
wo_cluster                  Fig. 5 "w/o Cluster": use_clusters=false (the cloud embedding stays;
                            selection and loss still derive their target and SDF from the cloud).
wo_physics_selection        Table IV "w/o" physics-aware evaluation: GeoDiff's own checkpoints
                            evaluated with use_physics_selection=false (one candidate). The switch does
                            not enter training (``GeodiffModel.compute_loss``), so this equals training
                            with it off, and isolates the selection on identical weights.
wo_physics_loss             "w/o physics loss": use_physics_loss=false (L = L_recon), selection kept.
geodiff_guided              Beyond the paper: GeoDiff's own checkpoints evaluated with
                            guidance_scale=GUIDANCE_SCALE (collision + goal gradient on the predicted
                            clean trajectory at every DDIM step, then the same best-of-N selection).
geodiff_guided_final        geodiff_guided with the last DDIM step guided too (guidance_final_step): a
                            clean-sample model that maps every x_t to about one x0 undoes the earlier
                            steps' shifts, so only the last one can move what is executed.
guided_final_wo_selection   geodiff_guided_final without physics-aware selection (one candidate, guided at
                            every DDIM step, the last included): Table IV v2's "without selection" (issue 45).
                            The runner evaluates it only on a checkout whose GeodiffModel guides a lone
                            candidate (lerobot_geodiff.modeling_geodiff.GUIDES_WITHOUT_SELECTION; before,
                            it was sampled without a scene and would have evaluated as w/o selection).
geodiff_sampler_ddim4       geodiff's checkpoints sampled with 4 (5) DDIM steps instead of 10 (issue
geodiff_sampler_ddim5       42's decision-time target; evaluated beside geodiff on the same weights).
geodiff_epsilon             The recipe predicting the noise (epsilon) instead of the clean sample
                            (``--profile spread``): do its N candidates differ again? (Table IV v2: the
                            GeoDiff whose candidates spread, with selection and without guidance.)
epsilon_wo_selection        geodiff_epsilon's checkpoints with use_physics_selection=false (one candidate).
epsilon_margin2             geodiff_epsilon's checkpoints selecting at collision_margin=SELECTION_MARGIN
                            (2 cm, which catches 92 % of shelf-place's first contacts, docs/benchmarks.md);
                            the evaluator's model-based verdict keeps the default margin.
geodiff_ring                geodiff's checkpoints with resample_goal_offset=RING_OFFSET: a decision whose N
                            candidates all collide resamples them conditioned on goals moved k * 0.1 m
                            along a ring perpendicular to the way to the goal (candidates that differ by
                            design; Table IV v2). Needs the goal input (goal-given tasks).
geodiff_distractor          GeoDiff trained on the demos recorded with a DISTRACTOR box in their clouds
                            (rendered, never touched, at random near the path on half the layouts; the
                            same expert actions), the goal given on every task; Table IV v2's policies
                            whose conditioning has seen a box that does not change the task.
distractor_ring             geodiff_distractor's checkpoints + the goal ring (selection, no guidance).
distractor_ring_guided      ... + the goal ring + guidance (GUIDANCE_SCALE, the last DDIM step too).
distractor_wo_selection     ... with use_physics_selection=false (one candidate, no guidance).
distractor_guided_only      ... one candidate, guided (GUIDANCE_SCALE, the last step too).
dp3_distractor              DP3-style trained on the same distractor demos, the goal given.
slotfree_*                  geodiff's checkpoints with condition_on_other_clusters=false (F as eq. 2
                            prints it: no other-cluster slots; an obstacle no demo had fills slot 0 of a
                            pick-place frame, whose demo frames all have four empty slots, so on
                            pick-place these weights see the same F they trained on). slotfree:
                            selection; _ring: + the goal ring; _ring_guided: + guidance (GUIDANCE_SCALE,
                            the last step too); _wo_selection: one candidate; _guided_only: one guided
                            candidate. Table IV v2 (issue 45), pick-place (method_tasks).
geodiff_boxaug              GeoDiff trained with a random box drawn into the encoded clouds of half the
                            samples (augment_distractor_prob=0.5, cloud_augmentation) and F without the
                            other-cluster slots, the goal given (Table IV v2, issue 45); boxaug_ring,
                            boxaug_ring_guided, boxaug_wo_selection, boxaug_guided_only: its weights
                            with the slotfree_* variants' inference settings. geodiff_clutteraug and
                            clutteraug_*: the same with augment_distractor_kind="clutter" (bars, posts
                            and blocks where the path runs, the visible faces, the env's point density).
geodiff_crop                GeoDiff whose point encoder sees only the points within ENCODER_CROP's radius
                            (0.08 m = max_target_radius) of the end-effector or c_target, the goal given
                            (Table IV v2, issue 45); crop_ring, crop_ring_guided, crop_wo_selection,
                            crop_guided_only: its weights with the slotfree_* variants' inference settings.
geodiff_goal_blind          GeoDiff never given the goal (DP3's protocol): differs from geodiff only on
dp3_goal_blind              the tasks of HIDDEN_GOAL_TASKS; likewise DP3-style.
geodiff_prerecipe           GeoDiff's recipe before issue 25 (``recipe_study/geodiff_prerecipe.json``:
                            epsilon prediction, a 32-64-128 encoder on the latest cloud; the profiles'
                            warm-up): the recipe study's baseline, which its levers
                            (``RECIPE_LEVERS``) change one at a time.
geodiff_eq16                The recipe with L_goal as eq. 16 prints it, ||p_T - g||^2
                            (``recipe_study/geodiff_eq16.json``); geodiff charges it only beyond the demo
                            chunk's own end distance (``goal_loss_reference="demo"``).
geodiff_depth               GeoDiff trained on the same demos recorded as raw depth frames + calibration
                            (``--geometry_obs=depth``: no cloud in the data; the preprocessor builds it,
                            issue 13) and evaluated on the env's depth frames (``geometry_obs=both``:
                            the policy's depth step replaces the env cloud, which only the evaluator's
                            collision metric reads). Same config as geodiff.
==========================  ==========================================================================
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_geodiff.envs.metaworld_pc import HIDDEN_GOAL_TASKS

REPO_ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO_ROOT / "configs" / "policy"
# Step of the sampling-time guidance (GeodiffConfig.guidance_scale) the geodiff_guided variant uses.
GUIDANCE_SCALE = 0.1
SELECTION_MARGIN = 0.02  # metres: epsilon_margin2's eq. 10 margin at evaluation
# resample_goal_offset of the goal-ring variants (metres: resampling round k moves the goal k * 0.1 m).
RING_OFFSET = 0.1
# Table IV v2's distractor (issue 45): the obstacle kind its distractor-trained methods saw in their clouds.
DISTRACTOR = "bar"


@dataclass(frozen=True)
class Method:
    """One benchmarked method.

    Attributes:
        key: identifier used in paths and JSON.
        label: name in tables and plots.
        config_file: ``configs/policy/`` file passed as ``lerobot-train --config_path``.
        needs_pixels: evaluate with the env's RGB image (``--env.use_pixels=true``).
        trained_as: evaluate the checkpoints of this other method instead of training (an
            inference-time ablation); None = trained itself.
        eval_overrides: policy config fields changed at evaluation (like ``lerobot-eval
            --policy.<field>=...``).
        paper_key: column of the paper's Tables II/III this method corresponds to.
        group: "main" (Tables II-III, Fig. 4) or "ablation" (Fig. 5, Table IV).
        geometry_obs: which recording of the task's demos it trains on: "cloud" (the shared
            dataset) or "depth" (the same demos as depth frames + calibration).
        train_overrides: ``--policy.*`` fields of its training (after the profile's: the method's
            win), e.g. one lever of the recipe study.
        goal_observable: trains on the demos recorded with the goal position (``observation.goal``)
            and is evaluated with ``--env.goal_observable=true`` (the goal-given protocol): True on
            every task, ``"hidden"`` on the tasks whose goal the cloud does not show
            (``envs.metaworld_pc.HIDDEN_GOAL_TASKS``), False never.
        ema: LeRobot 0.7's ``lerobot-train --ema.type`` (``warmup``: Diffusion Policy's schedule,
            power 0.75, max decay 0.9999) of its training, None for none. With EMA every
            evaluation rolls out the averaged weights (``checkpoints/<step>/pretrained_model_ema``),
            as Diffusion Policy and DP3 do; a method ``trained_as`` another uses that one's.
        distractor: None, or an obstacle kind: trains on the demos recorded with that box as a
            distractor in their clouds (``make_metaworld_dataset.py --distractor``: rendered, never
            touched, at random near the path on half the layouts); the same expert actions.
    """

    key: str
    label: str
    config_file: str
    needs_pixels: bool = False
    trained_as: str | None = None
    eval_overrides: dict[str, Any] = field(default_factory=dict)
    paper_key: str | None = None
    group: str = "ablation"
    geometry_obs: str = "cloud"
    train_overrides: dict[str, Any] = field(default_factory=dict)
    ema: str | None = None
    goal_observable: bool | str = False
    distractor: str | None = None

    @property
    def records_selection(self) -> bool:
        """Its final held-out evaluation records every decision's candidates (the candidates plot):
        GeoDiff itself, the earlier recipes its runs were trained with under that name, and the
        spread screen's epsilon recipe."""
        return self.key in ("geodiff", "geodiff_prerecipe", "geodiff_goal_sample", "geodiff_eq16", "geodiff_epsilon")

    def __post_init__(self) -> None:
        if self.goal_observable not in (True, False, "hidden"):
            raise ValueError(f"Method {self.key}: goal_observable must be True, False or 'hidden', got {self.goal_observable!r}")

    def goal_given(self, task: str) -> bool:
        """Whether it reads the goal position on ``task`` (``goal_observable``)."""
        return self.goal_observable is True or (self.goal_observable == "hidden" and task in HIDDEN_GOAL_TASKS)

    def recording_for(self, task: str) -> str:
        """Which recording of ``task``'s demos it trains on: ``geometry_obs``, plus ``-goal`` when it
        reads the goal position there, plus ``-d<kind>`` with a distractor (``runner.parse_recording``)."""
        return (self.geometry_obs + ("-goal" if self.goal_given(task) else "")
                + (f"-d{self.distractor}" if self.distractor else ""))

    @property
    def guides_without_selection(self) -> bool:
        """It asks for sampling-time guidance on a policy that samples one candidate (selection off)."""
        policy = {**self.config()["policy"], **self.train_overrides, **self.eval_overrides}
        selects = policy.get("use_physics_selection", True) and policy.get("num_candidates", 5) > 1
        return policy.get("guidance_scale", 0.0) > 0 and not selects

    @property
    def config_path(self) -> Path:
        return CONFIG_DIR / self.config_file

    def config(self) -> dict[str, Any]:
        return json.loads(self.config_path.read_text())

    @property
    def policy_type(self) -> str:
        return self.config()["policy"]["type"]

    @property
    def train_key(self) -> str:
        """The method whose training run this method evaluates."""
        return self.trained_as or self.key


# One lever each against the recipe before issue 25 (geodiff_prerecipe; the reference recipes: DP3's
# dp3.yaml, Diffusion Policy's): what it changes and why, as its label says.
PRERECIPE_CONFIG = "recipe_study/geodiff_prerecipe.json"
EQ16_CONFIG = "recipe_study/geodiff_eq16.json"
RECIPE_LEVERS = (
    Method("geodiff_sample", "GeoDiff, predict the clean sample", PRERECIPE_CONFIG,
           train_overrides={"prediction_type": "sample"}),
    Method("geodiff_ema", "GeoDiff, EMA of the weights", PRERECIPE_CONFIG, ema="warmup"),
    Method("geodiff_warmup500", "GeoDiff, 500 warm-up steps", PRERECIPE_CONFIG,
           train_overrides={"scheduler_warmup_steps": 500}),
    # DP3's horizon 4 / 3 executed needs a 2-level U-Net (LeRobot's horizon % 2^levels rule); 8 / 4
    # replans twice as often as 16 / 8 with the same U-Net.
    Method("geodiff_chunk8", "GeoDiff, horizon 8, 4 executed", PRERECIPE_CONFIG,
           train_overrides={"horizon": 8, "n_action_steps": 4, "drop_n_last_frames": 3}),
    Method("geodiff_dp3cond", "GeoDiff, DP3's encoder on both clouds", PRERECIPE_CONFIG,
           train_overrides={"pointcloud_encoder_dims": [64, 128, 256], "pointcloud_obs_steps": 2}),
    Method("geodiff_goal", "GeoDiff, goal position given", PRERECIPE_CONFIG, goal_observable=True),
    # The first combination (goal given, clean sample, 500 warm-up steps; trained as geodiff before
    # DP3's encoder joined the recipe).
    Method("geodiff_goal_sample", "GeoDiff, goal + clean sample + 500 warm-up", "recipe_study/geodiff_goal_sample.json",
           goal_observable="hidden"),
    # The recipe with L_goal as eq. 16 prints it (trained as geodiff before L_goal was charged only
    # beyond the demo chunk's own end distance, goal_loss_reference="demo").
    Method("geodiff_eq16", "GeoDiff, L_goal as eq. 16", EQ16_CONFIG, goal_observable="hidden"),
    # Which physics term (eqs. 14-16) costs the shelf-place demo fit (geodiff_eq16: 4/10, w/o physics loss 10/10).
    Method("geodiff_no_goal_loss", "GeoDiff, lambda_g = 0 (no L_goal)", EQ16_CONFIG, goal_observable="hidden",
           train_overrides={"lambda_goal": 0.0}),
    Method("geodiff_no_cont_loss", "GeoDiff, lambda_s = 0 (no L_cont)", EQ16_CONFIG, goal_observable="hidden",
           train_overrides={"lambda_smooth": 0.0}),
    # The one GeoDiff part no hand-insert run had removed (fit 3-5/10 with each other part off, DP3-style 9/10).
    Method("geodiff_no_task_label", "GeoDiff, no task label l", "geodiff.json", goal_observable="hidden",
           train_overrides={"use_task_label": False}),
    # Inference cost (issue 25, item 4): the same weights sampled with fewer DDIM steps.
    *(Method(f"geodiff_ddim{k}", f"GeoDiff, DDIM {k} steps", PRERECIPE_CONFIG, trained_as="geodiff_prerecipe",
             eval_overrides={"num_inference_steps": k}) for k in (4, 2)),
    *(Method(f"geodiff_recipe_ddim{k}", f"GeoDiff (L_goal as eq. 16), DDIM {k} steps", EQ16_CONFIG, trained_as="geodiff_eq16",
             goal_observable="hidden", eval_overrides={"num_inference_steps": k}) for k in (4, 2)),
)


def _inference_variants(prefix: str, label: str, trained_as: str, base: dict[str, Any], **common) -> tuple[Method, ...]:
    """``trained_as``'s weights with selection, the goal ring and guidance on or off (Table IV v2)."""
    ring = {**base, "resample_goal_offset": RING_OFFSET}
    guidance = {"guidance_scale": GUIDANCE_SCALE, "guidance_final_step": True}
    one = {**base, "use_physics_selection": False}
    variants = (
        (f"{prefix}_ring", " + goal ring", ring),
        (f"{prefix}_ring_guided", " + goal ring + guidance", {**ring, **guidance}),
        (f"{prefix}_wo_selection", ", w/o selection", one),
        (f"{prefix}_guided_only", " + guidance, w/o selection", {**one, **guidance}),
    )
    return tuple(Method(key, label + suffix, "geodiff.json", trained_as=trained_as, eval_overrides=overrides, **common)
                 for key, suffix, overrides in variants)


def _distractor_methods() -> tuple[Method, ...]:
    """GeoDiff and DP3-style trained on the demos recorded with the ``DISTRACTOR`` box in their clouds
    (goal given on every task: the goal ring needs it), and GeoDiff's inference variants on them."""
    common = {"goal_observable": True, "distractor": DISTRACTOR}
    label = "GeoDiff (distractor demos)"
    return (
        Method("geodiff_distractor", label, "geodiff.json", **common),
        *_inference_variants("distractor", label, "geodiff_distractor", {}, **common),
        Method("dp3_distractor", "DP3-style (distractor demos)", "dp3_style.json", **common),
    )


BOX_AUGMENTATION = {"augment_distractor_prob": 0.5, "condition_on_other_clusters": False}


def _box_augmentation_methods() -> tuple[Method, ...]:
    """GeoDiff trained on clouds with random boxes drawn in (module docstring, ``geodiff_boxaug``),
    and with clutter-like ones (``geodiff_clutteraug``)."""
    common = {"goal_observable": True}
    label = "GeoDiff (box-augmented clouds)"
    clutter = {**BOX_AUGMENTATION, "augment_distractor_kind": "clutter"}
    clutter_label = "GeoDiff (clutter-augmented clouds)"
    return (Method("geodiff_boxaug", label, "geodiff.json", train_overrides=BOX_AUGMENTATION, **common),
            *_inference_variants("boxaug", label, "geodiff_boxaug", {}, **common),
            Method("geodiff_clutteraug", clutter_label, "geodiff.json", train_overrides=clutter, **common),
            *_inference_variants("clutteraug", clutter_label, "geodiff_clutteraug", {}, **common))


# The largest target cluster (GeometryParams.max_target_radius) and the gripper (ee_exclusion_radius
# 0.07 m) fit; the bar of pick-place's expert path is in view on 23 % of its frames (seeds 300-304,
# bench_obstacle_features.py --crop-radius; 33 % at 0.1 m, 100 % at 0.2 m).
ENCODER_CROP = {"encoder_crop_radius": 0.08}


def _encoder_crop_methods() -> tuple[Method, ...]:
    """GeoDiff whose point encoder sees the cloud only around the hand and c_target (``geodiff_crop``)."""
    common = {"goal_observable": True}
    label = "GeoDiff (encoder crop 8 cm)"
    return (Method("geodiff_crop", label, "geodiff.json", train_overrides=ENCODER_CROP, **common),
            *_inference_variants("crop", label, "geodiff_crop", {}, **common))


def _slot_free_methods() -> tuple[Method, ...]:
    """geodiff's weights with the other-cluster slots out of F (``condition_on_other_clusters=false``)
    and selection, the goal ring and guidance on or off (module docstring, ``slotfree_*``)."""
    free = {"condition_on_other_clusters": False}
    label = "GeoDiff, F without other-cluster slots"
    return (Method("slotfree", label, "geodiff.json", trained_as="geodiff", goal_observable="hidden", eval_overrides=free),
            *_inference_variants("slotfree", label, "geodiff", free, goal_observable="hidden"))


METHODS: dict[str, Method] = {
    m.key: m
    for m in (
        Method("geodiff", "GeoDiff", "geodiff.json", paper_key="geodiff", group="main", goal_observable="hidden"),
        Method("dp", "DP (image)", "dp_image.json", needs_pixels=True, paper_key="dp", group="main"),
        Method("dp3", "DP3-style", "dp3_style.json", paper_key="dp3", group="main", goal_observable="hidden"),
        Method("geodiff_goal_blind", "GeoDiff, goal-blind", "geodiff.json"),
        Method("dp3_goal_blind", "DP3-style, goal-blind", "dp3_style.json"),
        Method("geodiff_prerecipe", "GeoDiff, recipe before issue 25", PRERECIPE_CONFIG),
        Method("proprio_only", "Proprio-only", "geodiff_proprio_only.json", goal_observable="hidden"),
        Method("wo_cluster", "w/o cluster", "geodiff_wo_cluster.json", goal_observable="hidden"),
        Method(
            "wo_physics_selection",
            "w/o physics selection",
            "geodiff_wo_physics_selection.json",
            trained_as="geodiff",
            eval_overrides={"use_physics_selection": False},
            goal_observable="hidden",
        ),
        Method("wo_physics_loss", "w/o physics loss", "geodiff_wo_physics_loss.json", goal_observable="hidden"),
        Method(
            "geodiff_guided",
            "GeoDiff + guidance",
            "geodiff.json",
            trained_as="geodiff",
            eval_overrides={"guidance_scale": GUIDANCE_SCALE},
            goal_observable="hidden",
        ),
        Method(
            "geodiff_guided_final",
            "GeoDiff + guidance, last step too",
            "geodiff.json",
            trained_as="geodiff",
            eval_overrides={"guidance_scale": GUIDANCE_SCALE, "guidance_final_step": True},
            goal_observable="hidden",
        ),
        # Table IV v2 (issue 45): guidance without selection (runner.unsupported_guidance).
        Method(
            "guided_final_wo_selection",
            "GeoDiff + guidance (last step too), w/o physics selection",
            "geodiff.json",
            trained_as="geodiff",
            eval_overrides={"use_physics_selection": False, "guidance_scale": GUIDANCE_SCALE, "guidance_final_step": True},
            goal_observable="hidden",
        ),
        # Issue 42: the decision-time target (<= 60 ms at N = 5 on one thread) needs fewer DDIM steps;
        # the default changes only if these match geodiff's success on the same weights.
        *(Method(f"geodiff_sampler_ddim{k}", f"GeoDiff, DDIM {k} steps", "geodiff.json", trained_as="geodiff",
                 goal_observable="hidden", eval_overrides={"num_inference_steps": k}) for k in (4, 5)),
        Method("geodiff_epsilon", "GeoDiff, the recipe predicting epsilon", "geodiff.json",
               goal_observable="hidden", train_overrides={"prediction_type": "epsilon"}),
        Method("epsilon_wo_selection", "GeoDiff predicting epsilon, w/o physics selection", "geodiff.json",
               trained_as="geodiff_epsilon", goal_observable="hidden",
               eval_overrides={"use_physics_selection": False}),
        Method("epsilon_margin2", "GeoDiff predicting epsilon, 2 cm selection margin", "geodiff.json",
               trained_as="geodiff_epsilon", goal_observable="hidden",
               eval_overrides={"collision_margin": SELECTION_MARGIN}),
        Method("geodiff_depth", "GeoDiff (depth data)", "geodiff.json", geometry_obs="depth"),
        # Table IV v2 (issue 45): candidates that differ by design, and policies whose conditioning saw boxes.
        Method("geodiff_ring", "GeoDiff + goal-ring resampling", "geodiff.json", trained_as="geodiff",
               goal_observable="hidden", eval_overrides={"resample_goal_offset": RING_OFFSET}),
        *_distractor_methods(),
        *_slot_free_methods(),
        *_box_augmentation_methods(),
        *_encoder_crop_methods(),
        # The recipe study (issue 25, --profile recipe): GeoDiff with one lever changed each.
        *RECIPE_LEVERS,
    )
}
MAIN_METHODS = ("dp", "dp3", "geodiff")
ABLATION_METHODS = ("geodiff", "proprio_only", "wo_cluster", "wo_physics_selection", "wo_physics_loss", "dp3")
# Table IV: the physics half of the method, on and off (and the guidance beyond the paper).
PHYSICS_METHODS = ("geodiff", "wo_physics_selection", "wo_physics_loss", "geodiff_guided", "geodiff_guided_final")
# Table IV v2 (issue 45, --profile table4_v2): selection x guidance on the same weights, DP3-style, and
# the epsilon recipe whose candidates spread, on layouts with an obstacle.
OBSTACLE_METHODS = ("geodiff_guided_final", "guided_final_wo_selection", "geodiff", "wo_physics_selection", "dp3",
                    "geodiff_epsilon", "geodiff_ring", "distractor_ring_guided", "distractor_ring", "geodiff_distractor",
                    "distractor_wo_selection", "distractor_guided_only", "dp3_distractor", "slotfree_ring_guided",
                    "slotfree_ring", "slotfree", "slotfree_wo_selection", "slotfree_guided_only", "boxaug_ring_guided",
                    "boxaug_ring", "geodiff_boxaug", "boxaug_wo_selection", "boxaug_guided_only", "clutteraug_ring_guided",
                    "clutteraug_ring", "geodiff_clutteraug", "clutteraug_wo_selection", "clutteraug_guided_only",
                    "crop_ring_guided", "crop_ring", "geodiff_crop", "crop_wo_selection", "crop_guided_only")


def get_methods(keys) -> list[Method]:
    unknown = [k for k in keys if k not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    return [METHODS[k] for k in keys]


def trained_methods(methods: list[Method]) -> list[Method]:
    """The methods that need a training run (derived variants bring in their base)."""
    keys: list[str] = []
    for m in methods:
        if m.train_key not in keys:
            keys.append(m.train_key)
    return [METHODS[k] for k in keys]
