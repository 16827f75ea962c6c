"""Procedural motion for the Anny rig: smooth 60 fps sequences and random poses.

Anny ships no joint limits and no playable motion, so motions are written here as smooth
functions of time (sums of sinusoids and cosine-eased keyframes) over a handful of major joints,
in Anny's ``local-ref`` parameterisation (per-bone rotation relative to the parent, in world-aligned
axes at the joint).  Conventions checked numerically on the rig (x = the body's left, -y front):

* ``upperleg01``: -x flexes the hip (leg forward); -y abducts the left leg (+y the right).
* ``lowerleg01``: +x bends the knee.  ``lowerarm01``: -x bends the elbow (forearm forward).
* ``upperarm01``: -y abducts the left arm (+y the right); -x raises the arm forward.
* ``spine0k``: +x bends forward.  The root delta is the global transform (yaw about +z, translation).

Every sequence starts in the rest pose (so the cloth starts at its rest shape) and eases into the
motion over :data:`EASE_IN` seconds.  Angles are in degrees on the LEFT side; the right side is
derived (antiphase for gait) and :func:`mirror` swaps left and right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FPS = 60
EASE_IN = 0.6  # s
#: bound on any joint's angular speed (deg/s), about a jogging knee: keeps the cloth simulator stable
MAX_JOINT_SPEED = 720.0
#: motion classes; ``HARD_MOTIONS`` are the poses far from walking (raised legs, squats, sitting, kneeling)
MOTIONS = ("walk", "run", "turn", "side_step", "lunge", "sit_stand", "arm_swing", "random",
           "kick_front", "kick_side", "squat", "sit", "wide_stance", "kneel", "step_over", "run_long", "walk_turn")
HARD_MOTIONS = ("kick_front", "kick_side", "squat", "sit", "kneel", "step_over", "wide_stance", "lunge")
#: motions during which a seat collider appears under the pelvis (see models/scene.py)
SEATED_MOTIONS = ("sit",)
#: seconds a motion segment lasts by default inside a chained sequence
SEGMENT_SECONDS = {"sit": 2.6, "kneel": 2.2, "squat": 2.0, "kick_front": 1.8, "kick_side": 1.8, "step_over": 1.8}

#: hand-tuned joint ranges for random poses: joint -> ((xmin, xmax), (ymin, ymax), (zmin, zmax)) deg,
#: for the LEFT side (right side mirrored)
JOINT_RANGES: dict[str, tuple[tuple[float, float], ...]] = {
    "spine04": ((-5, 15), (-6, 6), (-10, 10)),
    "spine02": ((-5, 10), (-6, 6), (-10, 10)),
    "neck01": ((-10, 20), (-10, 10), (-25, 25)),
    "upperleg01.L": ((-55, 20), (-25, 5), (-15, 15)),
    "lowerleg01.L": ((0, 80), (0, 0), (0, 0)),
    "foot.L": ((-20, 20), (-5, 5), (-5, 5)),
    "upperarm01.L": ((-70, 30), (-50, 35), (-20, 20)),
    "lowerarm01.L": ((-100, 0), (0, 0), (-10, 10)),
}


def rot_xyz(deg: np.ndarray) -> np.ndarray:
    """(..., 3) Euler angles in degrees -> (..., 3, 3) rotation Rz @ Ry @ Rx."""
    x, y, z = np.radians(deg[..., 0]), np.radians(deg[..., 1]), np.radians(deg[..., 2])
    cx, sx, cy, sy, cz, sz = np.cos(x), np.sin(x), np.cos(y), np.sin(y), np.cos(z), np.sin(z)
    one, zero = np.ones_like(x), np.zeros_like(x)
    rx = np.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).reshape(x.shape + (3, 3))
    ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(x.shape + (3, 3))
    rz = np.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).reshape(x.shape + (3, 3))
    return rz @ ry @ rx


@dataclass
class Motion:
    """A motion clip.

    Attributes:
        name: motion type; angles: joint label -> (T, 3) Euler degrees;
        root_yaw: (T,) degrees about +z; root_trans: (T, 3) metres.
    """

    name: str
    angles: dict[str, np.ndarray]
    root_yaw: np.ndarray
    root_trans: np.ndarray

    @property
    def num_frames(self) -> int:
        return len(self.root_yaw)

    def pose_parameters(self, bone_labels: list[str]) -> np.ndarray:
        """(T, J, 4, 4) float32 local-ref pose parameters for Anny."""
        T, J = self.num_frames, len(bone_labels)
        P = np.tile(np.eye(4, dtype=np.float32), (T, J, 1, 1))
        for joint, a in self.angles.items():
            P[:, bone_labels.index(joint), :3, :3] = rot_xyz(a)
        P[:, 0, :3, :3] = rot_xyz(np.stack([np.zeros(T), np.zeros(T), self.root_yaw], -1))
        P[:, 0, :3, 3] = self.root_trans
        return P

    def max_angular_speed(self) -> float:
        """Largest per-axis joint angular speed over the clip, degrees per second."""
        speeds = [np.abs(np.diff(a, axis=0)).max() * FPS for a in self.angles.values()]
        speeds.append(np.abs(np.diff(self.root_yaw)).max() * FPS)
        return float(max(speeds))


def _right(joint: str) -> str:
    return joint[:-2] + ".R"


def mirror(m: Motion) -> Motion:
    """Swap left and right: reflect across x = 0 (y and z rotations change sign)."""
    flip = np.array([1.0, -1.0, -1.0])
    angles = {}
    for j, a in m.angles.items():
        target = _right(j) if j.endswith(".L") else j[:-2] + ".L" if j.endswith(".R") else j
        angles[target] = a * flip
    trans = m.root_trans * np.array([-1.0, 1.0, 1.0])
    return Motion(m.name + "_mirror", angles, -m.root_yaw, trans)


def _ease(t: np.ndarray) -> np.ndarray:
    s = np.clip(t / EASE_IN, 0, 1)
    return s * s * (3 - 2 * s)


def _zeros(T: int) -> np.ndarray:
    return np.zeros((T, 3))


def _gait(t, freq, hip, knee, arm, elbow, lean):
    """Left/right antiphase gait angles (walk / run)."""
    ph = 2 * np.pi * freq * t
    out = {}
    for side, sgn in ((".L", 1.0), (".R", -1.0)):
        s = np.sin(ph + (0 if sgn > 0 else np.pi))
        c = np.cos(ph + (0 if sgn > 0 else np.pi))
        hipx = -hip * s  # forward when s > 0
        kneex = knee * np.clip(c, 0, None) ** 1.5 + 0.15 * knee
        a = _zeros(len(t))
        a[:, 0] = hipx
        out["upperleg01" + side] = a
        k = _zeros(len(t))
        k[:, 0] = kneex
        out["lowerleg01" + side] = k
        ar = _zeros(len(t))
        ar[:, 0] = arm * s  # arms swing opposite to the leg on the same side
        out["upperarm01" + side] = ar
        el = _zeros(len(t))
        el[:, 0] = -elbow
        out["lowerarm01" + side] = el
    sp = _zeros(len(t))
    sp[:, 0] = lean
    sp[:, 2] = 4 * np.sin(ph)
    out["spine04"] = sp
    return out


def _keyframes(rng, T: int, period: float, scale: float) -> dict[str, np.ndarray]:
    """Random poses every ``period`` seconds, cosine-interpolated (C1 smooth)."""
    n = int(np.ceil(T / (period * FPS))) + 2
    t = np.arange(T) / FPS
    out = {}
    for joint, ranges in JOINT_RANGES.items():
        for side_joint, sgn in ((joint, 1.0), (_right(joint), -1.0)) if joint.endswith(".L") else ((joint, 1.0),):
            keys = np.stack([rng.uniform(lo, hi, n) * scale for lo, hi in ranges], -1)
            keys[0] = 0.0  # start in the rest pose
            if sgn < 0:
                keys = keys * np.array([1.0, -1.0, -1.0])
            u = t / period
            i = np.minimum(u.astype(int), n - 2)
            f = u - i
            w = (1 - np.cos(np.pi * f)) / 2
            out[side_joint] = keys[i] * (1 - w[:, None]) + keys[i + 1] * w[:, None]
    return out


def _hold(t: np.ndarray, rise: float, fall: float, total: float) -> np.ndarray:
    """(T,) smooth 0 -> 1 (over ``rise`` s) -> hold -> 0 (over the last ``fall`` s) profile."""
    up = np.clip(t / rise, 0, 1)
    down = np.clip((total - t) / fall, 0, 1)
    return np.minimum(up * up * (3 - 2 * up), down * down * (3 - 2 * down))


def _joints(T: int, **named) -> dict[str, np.ndarray]:
    """Angle dict from keyword (T, 3) arrays; ``upperleg01_L`` -> ``upperleg01.L``."""
    return {k.replace("_L", ".L").replace("_R", ".R"): v for k, v in named.items()}


def _x(a: np.ndarray, y: np.ndarray | float = 0.0, z: np.ndarray | float = 0.0) -> np.ndarray:
    a = np.asarray(a, float)
    return np.stack([a, np.broadcast_to(y, a.shape), np.broadcast_to(z, a.shape)], -1)


def _raw_motion(name: str, T: int, rng: np.random.Generator):
    """Angles (not eased in), root yaw (T,) and root translation (T, 3) of one motion class."""
    t = np.arange(T) / FPS
    env = _ease(t)
    dur = T / FPS
    yaw = np.zeros(T)
    trans = np.zeros((T, 3))
    if name in ("kick_front", "kick_side"):
        # one leg raised slowly (forward, or sideways), held, lowered; arms out for balance
        s = _hold(t, 0.6 * dur / 1.8, 0.6 * dur / 1.8, dur)
        lift = rng.uniform(55, 85)
        knee = rng.uniform(0, 25)
        if name == "kick_front":
            leg = _x(-lift * s)
        else:
            leg = _x(-15 * s, -rng.uniform(40, 60) * s)
        ang = _joints(T, upperleg01_L=leg, lowerleg01_L=_x(knee * s),
                      upperleg01_R=_x(np.zeros(T), 6 * s), lowerleg01_R=_x(5 * s),
                      upperarm01_L=_x(np.zeros(T), -35 * s), upperarm01_R=_x(np.zeros(T), 35 * s),
                      spine04=_x(-8 * s if name == "kick_front" else np.zeros(T), 0.0, 0.0))
        return ang, yaw, trans
    if name in ("squat", "sit", "kneel"):
        s = _hold(t, 0.8 * dur / 2.2, 0.8 * dur / 2.2, dur)
        if name == "squat":
            # thighs near horizontal; a deeper knee bend (125 deg) folds the calf onto the thigh,
            # the skinned body self-intersects there and the cloth caught in the fold ends up inside
            # it (the gate rejected 96% of such frames of a knee skirt, re-simulated or not). The trunk
            # leans 12 deg (30 before): the short flared skirt keeps every squat frame with it; the knee
            # skirt still loses most of its squat frames either way (94% of knee_skirt.005 at 12 deg,
            # 91% at 30): its front is pinched in the crease between belly and horizontal thighs
            depth = rng.uniform(0.85, 1.0)
            hip, knee, ank = -90 * depth, 100 * depth, -22 * depth
            ang = {}
            for side, sgn in ((".L", 1.0), (".R", -1.0)):
                ang["upperleg01" + side] = _x(hip * s, -sgn * 12 * s)
                ang["lowerleg01" + side] = _x(knee * s)
                ang["foot" + side] = _x(ank * s)
            ang["spine04"] = _x(12 * depth * s)
            ang["upperarm01.L"] = _x(-55 * s)
            ang["upperarm01.R"] = _x(-55 * s)
        elif name == "sit":
            # down onto a chair (the scene adds the seat), sit, stand up
            hip, knee = -rng.uniform(82, 92), rng.uniform(85, 95)
            ang = {}
            for side, sgn in ((".L", 1.0), (".R", -1.0)):
                ang["upperleg01" + side] = _x(hip * s, -sgn * rng.uniform(0, 8) * s)
                ang["lowerleg01" + side] = _x(knee * s)
                ang["foot" + side] = _x(-8 * s)
            ang["spine04"] = _x(rng.uniform(5, 15) * s)
            ang["lowerarm01.L"] = _x(-50 * s)
            ang["lowerarm01.R"] = _x(-50 * s)
            trans[:, 1] = 0.10 * s  # the pelvis moves back over the seat
        else:  # kneel on one knee: the left thigh forward, the right knee down
            ang = _joints(T, upperleg01_L=_x(-rng.uniform(80, 95) * s), lowerleg01_L=_x(rng.uniform(85, 100) * s),
                          upperleg01_R=_x(rng.uniform(0, 10) * s), lowerleg01_R=_x(rng.uniform(95, 110) * s),
                          foot_R=_x(35 * s), spine04=_x(8 * s))
        return ang, yaw, trans
    if name == "wide_stance":
        s = _hold(t, 0.5, 0.5, dur)
        abd = rng.uniform(28, 40)
        ph = 2 * np.pi * rng.uniform(0.3, 0.5) * t
        sway = 6 * np.sin(ph) * s
        ang = _joints(T, upperleg01_L=_x(np.zeros(T), -abd * s + sway), upperleg01_R=_x(np.zeros(T), abd * s + sway),
                      lowerleg01_L=_x(10 * s), lowerleg01_R=_x(10 * s), foot_L=_x(np.zeros(T), abd * 0.6 * s),
                      foot_R=_x(np.zeros(T), -abd * 0.6 * s), spine04=_x(np.zeros(T), -sway * 0.5))
        return ang, yaw, trans
    if name == "step_over":
        # a high step over an obstacle with each leg in turn, moving forward
        ph = np.clip(t / dur, 0, 1)
        a = np.sin(np.pi * np.clip(ph * 2, 0, 1)) ** 2
        b = np.sin(np.pi * np.clip(ph * 2 - 1, 0, 1)) ** 2
        hip = rng.uniform(60, 80)
        ang = _joints(T, upperleg01_L=_x(-hip * a + 10 * b), lowerleg01_L=_x(90 * a + 10 * b),
                      upperleg01_R=_x(-hip * b + 10 * a), lowerleg01_R=_x(90 * b + 10 * a),
                      spine04=_x(6 * (a + b)), upperarm01_L=_x(np.zeros(T), -20 * (a + b)),
                      upperarm01_R=_x(np.zeros(T), 20 * (a + b)))
        trans[:, 1] = -0.35 * np.cumsum(env) / FPS
        return ang, yaw, trans
    if name == "walk_turn":
        freq = rng.uniform(0.8, 1.0)
        ang = _gait(t, freq, rng.uniform(18, 28), rng.uniform(35, 50), rng.uniform(15, 25), rng.uniform(10, 25), 2.0)
        yaw = rng.choice([-1, 1]) * rng.uniform(40, 70) * np.cumsum(env) / FPS
        trans[:, 1] = -rng.uniform(0.3, 0.5) * np.cumsum(env) / FPS  # forward in the body's (turning) frame
        return ang, yaw, trans
    if name == "run_long":
        freq = rng.uniform(1.0, 1.15)
        ang = _gait(t, freq, rng.uniform(40, 48), rng.uniform(70, 85), rng.uniform(35, 45), rng.uniform(70, 85), 10.0)
        trans[:, 1] = -rng.uniform(1.2, 1.6) * np.cumsum(env) / FPS
        return ang, yaw, trans
    if name in ("walk", "turn"):
        freq = rng.uniform(0.8, 1.0)
        ang = _gait(t, freq, rng.uniform(18, 28), rng.uniform(35, 50), rng.uniform(15, 25), rng.uniform(10, 25), 2.0)
        if name == "turn":
            rate = rng.choice([-1, 1]) * rng.uniform(45, 80)
            yaw = rate * np.cumsum(env) / FPS
        else:
            speed = rng.uniform(0.3, 0.6)
            trans[:, 1] = -speed * np.cumsum(env) / FPS
    elif name == "run":
        freq = rng.uniform(1.2, 1.4)
        ang = _gait(t, freq, rng.uniform(28, 38), rng.uniform(60, 80), rng.uniform(30, 45), rng.uniform(60, 80), 8.0)
        trans[:, 1] = -rng.uniform(0.8, 1.2) * np.cumsum(env) / FPS
        trans[:, 2] = 0.02 * np.abs(np.sin(2 * np.pi * freq * t))
    elif name == "side_step":
        freq = rng.uniform(0.6, 0.8)
        ph = 2 * np.pi * freq * t
        abd = rng.uniform(12, 20)
        ang = {}
        for side, sgn, off in ((".L", -1.0, 0.0), (".R", 1.0, np.pi)):
            a = _zeros(T)
            a[:, 1] = sgn * abd * np.clip(np.sin(ph + off), 0, None)
            a[:, 0] = -5
            ang["upperleg01" + side] = a
            k = _zeros(T)
            k[:, 0] = 10 + 15 * np.clip(np.sin(ph + off), 0, None)
            ang["lowerleg01" + side] = k
        trans[:, 0] = rng.choice([-1, 1]) * 0.25 * np.cumsum(env) / FPS
    elif name == "lunge":
        freq = rng.uniform(0.35, 0.5)
        s = (1 - np.cos(2 * np.pi * freq * t)) / 2  # 0 -> 1 -> 0
        depth = rng.uniform(0.6, 1.0)
        ang = {"upperleg01.L": np.stack([-50 * depth * s, 0 * s, 0 * s], -1),
               "lowerleg01.L": np.stack([65 * depth * s, 0 * s, 0 * s], -1),
               "upperleg01.R": np.stack([18 * depth * s, 0 * s, 0 * s], -1),
               "lowerleg01.R": np.stack([45 * depth * s, 0 * s, 0 * s], -1),
               "spine04": np.stack([8 * depth * s, 0 * s, 0 * s], -1)}
        trans[:, 2] = -0.12 * depth * s
    elif name == "sit_stand":
        freq = rng.uniform(0.25, 0.35)
        s = (1 - np.cos(2 * np.pi * freq * t)) / 2
        depth = rng.uniform(0.6, 1.0)
        ang = {}
        for side in (".L", ".R"):
            ang["upperleg01" + side] = np.stack([-70 * depth * s, 0 * s, 0 * s], -1)
            ang["lowerleg01" + side] = np.stack([95 * depth * s, 0 * s, 0 * s], -1)
            ang["foot" + side] = np.stack([-20 * depth * s, 0 * s, 0 * s], -1)
        ang["spine04"] = np.stack([25 * depth * s, 0 * s, 0 * s], -1)
        trans[:, 2] = -0.28 * depth * s
        trans[:, 1] = 0.06 * depth * s
    elif name == "arm_swing":
        freq = rng.uniform(0.4, 0.7)
        ph = 2 * np.pi * freq * t
        ang = {}
        for side, sgn in ((".L", 1.0), (".R", -1.0)):
            a = _zeros(T)
            a[:, 0] = -rng.uniform(30, 60) * np.sin(ph + (0 if sgn > 0 else rng.uniform(0, np.pi)))
            a[:, 1] = sgn * (-rng.uniform(10, 30)) * (1 - np.cos(ph)) / 2
            ang["upperarm01" + side] = a
            e = _zeros(T)
            e[:, 0] = -rng.uniform(10, 60) * (1 - np.cos(ph)) / 2
            ang["lowerarm01" + side] = e
        sw = _zeros(T)
        sw[:, 2] = 10 * np.sin(ph)
        ang["spine04"] = sw
    else:  # random
        ang = _keyframes(rng, T, period=rng.uniform(0.9, 1.3), scale=rng.uniform(0.5, 0.9))
    return ang, yaw, trans


def make_motion(name: str, duration: float, seed: int) -> Motion:
    """A smooth motion clip of ``duration`` seconds at :data:`FPS`, deterministic for a seed.

    It starts in the rest pose and eases in over :data:`EASE_IN` seconds.  Root translations are
    in the body's own frame at each instant (forward is -y of the current yaw)."""
    if name not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {name!r}")
    rng = np.random.default_rng(seed)
    T = int(round(duration * FPS))
    env = _ease(np.arange(T) / FPS)
    ang, yaw, trans = _raw_motion(name, T, rng)
    angles = {j: a * env[:, None] for j, a in ang.items()}
    return Motion(name, angles, yaw, _turning_path(yaw, trans))


def _turning_path(yaw: np.ndarray, local: np.ndarray) -> np.ndarray:
    """(T, 3) world root translation from a translation written in the body's frame and its yaw."""
    step = np.diff(local, axis=0, prepend=local[:1])
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    world = np.stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1], step[:, 2]], -1)
    out = np.cumsum(world, axis=0)
    out[:, 2] = local[:, 2]  # heights are absolute, not integrated
    return out + local[:1] * np.array([1.0, 1.0, 0.0])


@dataclass
class Segment:
    """One motion of a chained sequence: class, seconds, its own seed, mirrored or not."""

    name: str
    duration: float
    seed: int
    mirrored: bool = False


def chain_motion(segments: list[Segment], blend: float = 0.4) -> tuple[Motion, np.ndarray]:
    """Chain motions into one smooth clip: each segment cross-fades into the next over ``blend`` s.

    Joint angles are blended with a smoothstep weight; the root's yaw rate and its forward
    velocity (in the body's frame) are blended the same way and integrated, so the body keeps
    going where the previous motion left it.  The clip starts at rest (one ease-in for the whole
    sequence, hence one cloth settle).

    Returns:
        the motion (named ``a+b+c``), and (T,) int the segment each frame belongs to most.
    """
    if not segments:
        raise ValueError("chain_motion needs at least one segment")
    nb = int(round(blend * FPS))
    lens = [int(round(s.duration * FPS)) for s in segments]
    need = [nb * ((k > 0) + (k < len(lens) - 1)) for k in range(len(lens))]
    if any(n <= r for n, r in zip(lens, need)):
        raise ValueError(f"segments must outlast their blends ({blend} s at each joined end), got {lens} frames")
    starts = np.cumsum([0] + [n - nb for n in lens[:-1]])
    T = int(starts[-1] + lens[-1])
    weights = np.zeros((len(segments), T))
    raw = []
    for k, (seg, n, st) in enumerate(zip(segments, lens, starts)):
        ang, yaw, trans = _raw_motion(seg.name, n, np.random.default_rng(seg.seed))
        m = Motion(seg.name, ang, yaw, trans)
        if seg.mirrored:
            m = mirror(m)
        w = np.ones(n)
        ramp = np.linspace(0, 1, nb + 2)[1:-1]
        ramp = ramp * ramp * (3 - 2 * ramp)
        if k > 0:
            w[:nb] = ramp
        if k < len(segments) - 1:
            w[-nb:] = 1 - ramp
        weights[k, st:st + n] = w
        raw.append((m, n, st))
    weights /= weights.sum(0, keepdims=True)
    joints = sorted({j for m, _, _ in raw for j in m.angles})
    angles = {j: np.zeros((T, 3)) for j in joints}
    dyaw = np.zeros(T)
    dtrans = np.zeros((T, 3))
    height = np.zeros(T)
    for k, (m, n, st) in enumerate(raw):
        w = weights[k, st:st + n]
        for j, a in m.angles.items():
            angles[j][st:st + n] += w[:, None] * a
        dyaw[st:st + n] += w * np.diff(m.root_yaw, prepend=m.root_yaw[:1])
        dtrans[st:st + n] += w[:, None] * np.diff(m.root_trans, axis=0, prepend=m.root_trans[:1])
        height[st:st + n] += w * m.root_trans[:, 2]
    env = _ease(np.arange(T) / FPS)
    angles = {j: a * env[:, None] for j, a in angles.items()}
    yaw = np.cumsum(dyaw * env)
    local = np.cumsum(dtrans * env[:, None], axis=0)
    local[:, 2] = height * env
    label = np.argmax(weights, axis=0)
    return Motion("+".join(s.name for s in segments), angles, yaw, _turning_path(yaw, local)), label


def random_poses(count: int, seed: int, scale: float = 1.0, bone_labels: list[str] | None = None):
    """Independent random poses within :data:`JOINT_RANGES` (for estimator tests and augmentation).

    Returns:
        (count, J, 4, 4) float32 pose parameters if ``bone_labels`` is given, else the angle dict.
    """
    rng = np.random.default_rng(seed)
    angles = {}
    for joint, ranges in JOINT_RANGES.items():
        pairs = ((joint, 1.0), (_right(joint), -1.0)) if joint.endswith(".L") else ((joint, 1.0),)
        for j, sgn in pairs:
            a = np.stack([rng.uniform(lo, hi, count) * scale for lo, hi in ranges], -1)
            angles[j] = a * (np.array([1.0, -1.0, -1.0]) if sgn < 0 else 1.0)
    m = Motion("random", angles, rng.uniform(-180, 180, count), np.zeros((count, 3)))
    return m.pose_parameters(bone_labels) if bone_labels is not None else m
