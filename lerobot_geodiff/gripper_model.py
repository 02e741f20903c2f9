"""The whole gripper as boxes: the collision body of selection (eq. 10), L_col (eq. 17), guidance
and the model-based collision rate (paper Sec. III-B/C; eqs. 10 and 17 name one point, the
end-effector; here every step checks the hand, claws and pads).

Meta-World's Sawyer gripper, taken once from its MJCF (``metaworld/assets/objects/assets/
xyz_base.xml``: bodies ``right_hand`` (the gripper base mesh ``eGripperBase``), ``hand``,
``rightclaw`` / ``rightpad`` / ``leftclaw`` / ``leftpad``; every geom with collision bits), with
:func:`boxes_from_model`, and stored below as constants: nothing is read from a simulator at run
time. Meta-World holds the hand's orientation fixed (``mocap_quat = (1, 0, 1, 0)``, a 90 degree
turn about y), so each geom's bounding box is an axis-aligned box in the *world* frame at a fixed
offset from the reported hand position (``obs[:3]``, the ``hand`` body). The claws slide along
world y: open (``obs[3] = 1``, claws 0.10 m apart) they sit at the stored offsets; at opening
``o`` each finger box moves ``FINGER_TRAVEL * (1 - o)`` towards y = 0 (the two joints' limits,
0.04 and 0.03 m, are taken as symmetric: <= 5 mm error closed).

The opening over a chunk follows the candidate's own gripper channel (Meta-World: ``+1`` closes,
``-1`` opens): :func:`opening_from_commands`, a rate-limited first-order model measured on
pick-place (closing from 1.0 with a = +1 reaches 0.28 in 14 steps, ~0.05 a step; opening is as
fast; the fingers stop at ``CLOSED_OPENING`` = 0.27 closed on nothing).

Shapes: hand positions (..., T, 3) m; openings (..., T) in [0, 1]; boxes (..., T, K, 3) centres
and (..., T, K, 3) half sizes, K = ``len(SAWYER_GRIPPER_BOXES)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

# name -> (centre offset from the hand position, half sizes), world-aligned, metres, fingers open
# (obs[3] = 1). From boxes_from_model(<any Meta-World v3 model>) (tests/test_gripper_model.py
# re-derives them from the installed MJCF).
SAWYER_GRIPPER_BOXES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "right_hand": ((-0.0096, 0.0001, 0.0669), (0.0411, 0.0537, 0.0348)),  # the gripper base mesh
    "rightclaw": ((0.0000, -0.0500, 0.0000), (0.0150, 0.0030, 0.0450)),
    "rightpad": ((0.0000, -0.0470, 0.0000), (0.0150, 0.0030, 0.0450)),
    "leftclaw": ((0.0000, 0.0500, 0.0000), (0.0150, 0.0030, 0.0450)),
    "leftpad": ((0.0000, 0.0470, 0.0000), (0.0150, 0.0030, 0.0450)),
}
# Bodies whose collision geoms make the gripper (``hand`` itself has none: its rail is visual,
# contype 0, and lies inside the base box), and which of them slide with the fingers (+1: the
# right claw side, at negative y, moves +y when closing; -1 the left one).
SAWYER_GRIPPER_BODIES = ("right_hand", "hand", "rightclaw", "rightpad", "leftclaw", "leftpad")
FINGER_SIDE = {"rightclaw": 1.0, "rightpad": 1.0, "leftclaw": -1.0, "leftpad": -1.0}
# obs[3] is the claws' distance / 0.1 m: each claw travels 0.05 m from open (1) to touching (0).
FINGER_TRAVEL = 0.05
# Opening reached closing on nothing (measured, pick-place: 0.27-0.28) and the largest change of the
# opening in one env step at a full command (measured mean 0.051 over a full close / open).
CLOSED_OPENING = 0.27
OPENING_RATE = 0.05
# The hand's fixed orientation in Meta-World (SawyerXYZEnv: mocap_quat = (1, 0, 1, 0)), w x y z.
METAWORLD_HAND_QUAT = (1.0, 0.0, 1.0, 0.0)


def boxes_from_model(
    model,
    bodies: Sequence[str] = SAWYER_GRIPPER_BODIES,
    reference_body: str = "hand",
    reference_quat: Sequence[float] = METAWORLD_HAND_QUAT,
) -> dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """World-aligned bounding boxes of the collision geoms (contype | conaffinity > 0) of ``bodies``,
    relative to ``reference_body``'s position with that body turned to ``reference_quat``, every
    joint at 0 (fingers open): {body name: (centre offset, half sizes)}, one merged box per body.

    The derivation of :data:`SAWYER_GRIPPER_BOXES` (offline: it needs a MuJoCo model).
    """
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    mujoco.mj_kinematics(model, data)
    ref = model.body(reference_body).id
    ref_rot = data.xmat[ref].reshape(3, 3)
    quat = np.asarray(reference_quat, dtype=np.float64)
    want = np.zeros(9)
    mujoco.mju_quat2Mat(want, quat / np.linalg.norm(quat))
    want = want.reshape(3, 3)
    out = {}
    for name in bodies:
        body = model.body(name).id
        lows, highs = [], []
        for geom in np.flatnonzero(model.geom_bodyid == body):
            if not (model.geom_contype[geom] | model.geom_conaffinity[geom]):
                continue
            rot = data.geom_xmat[geom].reshape(3, 3)
            centre_local = model.geom_aabb[geom, :3]
            half_local = model.geom_aabb[geom, 3:]
            # Reference frame coordinates, then the world frame the hand is held at.
            centre = want @ (ref_rot.T @ (data.geom_xpos[geom] + rot @ centre_local - data.xpos[ref]))
            rot_world = want @ ref_rot.T @ rot
            half = np.abs(rot_world) @ half_local
            lows.append(centre - half)
            highs.append(centre + half)
        if lows:
            low, high = np.min(lows, axis=0), np.max(highs, axis=0)
            out[name] = (tuple(float(v) for v in (low + high) / 2), tuple(float(v) for v in (high - low) / 2))
    return out


def opening_from_commands(commands: torch.Tensor, start: torch.Tensor | float | None = None) -> torch.Tensor:
    """Finger opening at each step of a chunk from its gripper commands: (..., T) -> (..., T).

    o_t = clip(o_{t-1} - OPENING_RATE * clip(a_t, -1, 1), CLOSED_OPENING, 1), from o_{-1} =
    ``start`` ((...,) or a float, the observed ``obs[3]``) or, without one, the steady state of the
    first command (open if a_0 <= 0, else closed). The opening is a modelled quantity, not a
    gradient path: the result is detached.
    """
    commands = commands.detach().clamp(-1.0, 1.0)
    if start is None:
        opening = torch.where(commands[..., 0] > 0, torch.full_like(commands[..., 0], CLOSED_OPENING),
                              torch.ones_like(commands[..., 0]))
    else:
        opening = torch.as_tensor(start, dtype=commands.dtype, device=commands.device).expand(commands.shape[:-1])
        opening = opening.clamp(CLOSED_OPENING, 1.0)
    steps = []
    for t in range(commands.shape[-1]):
        opening = (opening - OPENING_RATE * commands[..., t]).clamp(CLOSED_OPENING, 1.0)
        steps.append(opening)
    return torch.stack(steps, dim=-1)


def _box_tables(like: torch.Tensor, boxes: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    names = list(boxes)
    centres = torch.tensor([boxes[n][0] for n in names], dtype=like.dtype, device=like.device)
    halves = torch.tensor([boxes[n][1] for n in names], dtype=like.dtype, device=like.device)
    side = torch.tensor([FINGER_SIDE.get(n, 0.0) for n in names], dtype=like.dtype, device=like.device)
    return centres, halves, side


def gripper_boxes(
    hand_positions: torch.Tensor, openings: torch.Tensor | None = None, boxes: dict = SAWYER_GRIPPER_BOXES
) -> tuple[torch.Tensor, torch.Tensor]:
    """The gripper's boxes at every step: (..., T, 3) hand positions, (..., T) openings (None: open)
    -> centres (..., T, K, 3) and half sizes (..., T, K, 3). Differentiable in the positions."""
    centres, halves, side = _box_tables(hand_positions, boxes)
    out = hand_positions.unsqueeze(-2) + centres  # (..., T, K, 3)
    if openings is not None:
        shift = FINGER_TRAVEL * (1.0 - openings.to(hand_positions.dtype)).unsqueeze(-1) * side  # (..., T, K)
        out = out + torch.stack([torch.zeros_like(shift), shift, torch.zeros_like(shift)], dim=-1)
    return out, halves.expand(out.shape)
