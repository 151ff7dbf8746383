"""People and carts: articulated body meshes that stand or walk along paths.

A person is built once from primitives in its body frame (origin on the floor
between the feet, x forward, y left, z up): legs with shoes, pelvis, torso,
shoulders, arms with hands, neck, head with hair. Walking swings the legs and
(opposite) arms with the gait phase, which follows the distance walked. Each
triangle carries an albedo (skin, shirt, trousers, shoes, hair) and a LiDAR
reflectivity; :meth:`Actor.mesh_at` returns the posed mesh in the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import o3d

from .paths import PolylinePath

__all__ = ["Appearance", "Actor", "Person", "Cart", "random_appearance", "MeshSnapshot", "snapshot"]

SKIN_TONES = [(0.93, 0.76, 0.64), (0.86, 0.66, 0.52), (0.72, 0.52, 0.38), (0.55, 0.38, 0.27), (0.40, 0.27, 0.19)]
SHIRTS = [
    (0.80, 0.12, 0.12),
    (0.15, 0.30, 0.75),
    (0.15, 0.55, 0.25),
    (0.95, 0.75, 0.10),
    (0.95, 0.95, 0.95),
    (0.45, 0.20, 0.55),
    (0.95, 0.45, 0.10),
    (0.10, 0.55, 0.60),
]
TROUSERS = [(0.12, 0.14, 0.30), (0.10, 0.10, 0.10), (0.35, 0.30, 0.22), (0.30, 0.32, 0.35), (0.18, 0.25, 0.45)]
HAIR = [(0.08, 0.06, 0.05), (0.30, 0.18, 0.08), (0.55, 0.40, 0.20), (0.20, 0.20, 0.20)]
SHOES = [(0.05, 0.05, 0.05), (0.35, 0.20, 0.10), (0.85, 0.85, 0.85)]


@dataclass(frozen=True)
class Appearance:
    """Colours and size of one person."""

    skin: tuple[float, float, float]
    shirt: tuple[float, float, float]
    trousers: tuple[float, float, float]
    hair: tuple[float, float, float]
    shoes: tuple[float, float, float]
    height: float = 1.72
    long_sleeves: bool = False


def random_appearance(rng: np.random.Generator) -> Appearance:
    """A plausible random person (colours from palettes, height 1.55-1.90 m)."""
    pick = lambda palette: tuple(palette[int(rng.integers(len(palette)))])  # noqa: E731
    return Appearance(
        pick(SKIN_TONES),
        pick(SHIRTS),
        pick(TROUSERS),
        pick(HAIR),
        pick(SHOES),
        float(rng.uniform(1.58, 1.88)),
        bool(rng.random() < 0.5),
    )


# ---------------------------------------------------------------- primitives


def _numpy(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


def _cylinder(
    radius: float, z0: float, z1: float, resolution: int = 14, scale=(1.0, 1.0), taper=(1.0, 1.0)
) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along z from ``z0`` to ``z1``; ``taper`` scales its radius at the two ends."""
    vertices, triangles = _numpy(o3d.geometry.TriangleMesh.create_cylinder(radius, z1 - z0, resolution, 1))
    vertices[:, 2] += (z0 + z1) / 2
    factor = np.interp(vertices[:, 2], [z0, z1], taper)
    vertices[:, 0] *= scale[0] * factor
    vertices[:, 1] *= scale[1] * factor
    return vertices, triangles


def _sphere(radius: float, centre, resolution: int = 10, scale=(1.0, 1.0, 1.0)):
    vertices, triangles = _numpy(o3d.geometry.TriangleMesh.create_sphere(radius, resolution))
    return vertices * np.asarray(scale) + np.asarray(centre), triangles


def _box(lo, hi):
    vertices, triangles = _numpy(o3d.geometry.TriangleMesh.create_box(*(np.subtract(hi, lo))))
    return vertices + np.asarray(lo), triangles


@dataclass
class _Part:
    """A rigid piece of a body: mesh in the body frame, colour key, the limb it moves with."""

    vertices: np.ndarray
    triangles: np.ndarray
    colour: str
    limb: str | None = None  # "left_leg", "right_leg", "left_arm", "right_arm"


_HIP_Z = 0.90
_KNEE_Z = 0.48
_SHOULDER_Z = 1.42
_ELBOW_DROP = 0.30
_LEG_Y = 0.095
_ARM_Y = 0.225


def _person_parts(long_sleeves: bool) -> list[_Part]:
    """The body of a 1.72 m person (scaled per person), limbs named for their joints."""
    parts: list[_Part] = []
    for side, limb in ((1, "left"), (-1, "right")):
        y = _LEG_Y * side
        thigh = _cylinder(0.088, _KNEE_Z - 0.02, _HIP_Z + 0.03, 14, taper=(0.78, 1.0))
        parts.append(_Part(thigh[0] + [0, y, 0], thigh[1], "trousers", f"{limb}_leg"))
        shin = _cylinder(0.068, 0.07, _KNEE_Z + 0.02, 14, taper=(0.75, 1.0))
        parts.append(_Part(shin[0] + [0, y, 0], shin[1], "trousers", f"{limb}_shin"))
        shoe = _box((-0.06, y - 0.045, 0.0), (0.19, y + 0.045, 0.075))
        parts.append(_Part(*shoe, "shoes", f"{limb}_shin"))
        ya = _ARM_Y * side
        upper = _cylinder(0.055, _SHOULDER_Z - _ELBOW_DROP - 0.02, _SHOULDER_Z + 0.02, 12, taper=(0.85, 1.0))
        parts.append(_Part(upper[0] + [0, ya, 0], upper[1], "shirt", f"{limb}_arm"))
        fore = _cylinder(0.045, _SHOULDER_Z - 0.57, _SHOULDER_Z - _ELBOW_DROP + 0.01, 12, taper=(0.8, 1.0))
        parts.append(_Part(fore[0] + [0, ya, 0], fore[1], "shirt" if long_sleeves else "skin", f"{limb}_forearm"))
        hand = _sphere(0.045, (0.0, ya, _SHOULDER_Z - 0.615), 8, (0.75, 0.55, 1.3))
        parts.append(_Part(*hand, "skin", f"{limb}_forearm"))
        shoulder = _sphere(0.065, (0.0, 0.185 * side, _SHOULDER_Z - 0.03), 8, (1.0, 1.0, 0.9))
        parts.append(_Part(*shoulder, "shirt"))
        eye = _sphere(0.013, (0.088, 0.036 * side, 1.615), 6)
        parts.append(_Part(*eye, "eyes"))
    parts.append(_Part(*_cylinder(0.19, 0.80, 0.99, 16, (0.64, 1.0)), "trousers"))
    torso, torso_triangles = _cylinder(0.20, 0.96, _SHOULDER_Z + 0.02, 16, (0.60, 1.0))
    # Narrower at the waist than at the chest, as a body is.
    taper = np.interp(torso[:, 2], [0.96, 1.25, _SHOULDER_Z + 0.02], [0.86, 1.0, 0.92])
    torso[:, :2] *= taper[:, None]
    parts.append(_Part(torso, torso_triangles, "shirt"))
    parts.append(_Part(*_cylinder(0.048, _SHOULDER_Z - 0.02, 1.53), "skin"))
    parts.append(_Part(*_sphere(0.100, (0.01, 0.0, 1.605), 14, (1.0, 0.86, 1.15)), "skin"))
    # Hair: a slightly larger cap shifted back and up, so the face stays skin-coloured.
    parts.append(_Part(*_sphere(0.104, (-0.028, 0.0, 1.635), 14, (1.0, 0.9, 1.06)), "hair"))
    return parts


def _cart_parts() -> list[_Part]:
    """A hospital/delivery cart: a box body on four wheels with a push handle."""
    parts = [
        _Part(*_box((-0.45, -0.28, 0.18), (0.45, 0.28, 0.85)), "body"),
        _Part(*_box((-0.47, -0.30, 0.85), (0.47, 0.30, 0.88)), "trim"),
        _Part(*_box((-0.56, -0.26, 0.98), (-0.53, 0.26, 1.01)), "trim"),
        _Part(*_box((-0.56, -0.27, 0.80), (-0.53, -0.24, 1.01)), "trim"),
        _Part(*_box((-0.56, 0.24, 0.80), (-0.53, 0.27, 1.01)), "trim"),
    ]
    for x in (-0.35, 0.35):
        for y in (-0.22, 0.22):
            parts.append(_Part(*_box((x - 0.06, y - 0.03, 0.0), (x + 0.06, y + 0.03, 0.18)), "wheel"))
    return parts


# ---------------------------------------------------------------- actors


@dataclass
class MeshSnapshot:
    """The dynamic objects at one time, merged: world vertices, triangles and per-triangle data."""

    vertices: np.ndarray  # V x 3 float32
    triangles: np.ndarray  # T x 3 uint32
    albedo: np.ndarray  # T x 3 uint8 (0..255)
    reflectivity: np.ndarray  # T float32
    instance: np.ndarray  # T int32
    bounds: dict[int, tuple[np.ndarray, np.ndarray]]  # instance -> (lo, hi) world AABB

    @property
    def empty(self) -> bool:
        return len(self.triangles) == 0


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class Actor:
    """A dynamic object: a set of rigid parts moved along a path (or standing)."""

    class_name = "object"

    def __init__(
        self,
        instance_id: int,
        parts: list[_Part],
        colours: dict[str, tuple],
        reflectivity: dict[str, float],
        path: PolylinePath | None = None,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        scale: float = 1.0,
    ):
        self.instance_id = int(instance_id)
        self.path = path
        self.pose = pose
        self._parts = parts
        self._scale = scale
        counts = [len(p.triangles) for p in parts]
        albedo = np.concatenate([np.tile(colours[p.colour], (n, 1)) for p, n in zip(parts, counts)])
        self._albedo = np.round(albedo * 255.0).astype(np.uint8)  # 0..255, as the static textures
        self._reflectivity = np.concatenate([np.full(n, reflectivity[p.colour]) for p, n in zip(parts, counts)]).astype(
            np.float32
        )
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts])[:-1]
        self._triangles = np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]).astype(np.uint32)

    def placement(self, time: float) -> tuple[np.ndarray, float, float, float]:
        """(xy, heading, distance walked, speed) at ``time``."""
        if self.path is None:
            return np.array(self.pose[:2]), float(self.pose[2]), 0.0, 0.0
        state = self.path.state(time)
        return state.xy, state.heading, state.walked, state.speed

    def limb_transform(self, limb: str, walked: float, speed: float) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) moving a limb's body-frame vertices: ``v' = v @ R.T + t``; identity for a rigid body."""
        return np.eye(3), np.zeros(3)

    def mesh_at(self, time: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(world vertices V x 3, triangles T x 3, albedo T x 3, reflectivity T) at ``time``."""
        xy, heading, walked, speed = self.placement(time)
        rotation = _rot_z(heading)
        translation = np.array([xy[0], xy[1], 0.0])
        posed = []
        cache: dict[str | None, tuple[np.ndarray, np.ndarray]] = {None: (np.eye(3), np.zeros(3))}
        for part in self._parts:
            if part.limb not in cache:
                cache[part.limb] = self.limb_transform(part.limb, walked, speed)
            limb_rot, limb_shift = cache[part.limb]
            posed.append(part.vertices @ limb_rot.T + limb_shift)
        vertices = np.concatenate(posed) * self._scale
        vertices = vertices @ rotation.T + translation
        return vertices.astype(np.float32), self._triangles, self._albedo, self._reflectivity


class Person(Actor):
    """A person standing at ``pose`` (x, y, heading) or walking along ``path``."""

    class_name = "person"

    def __init__(
        self,
        instance_id: int,
        appearance: Appearance,
        path: PolylinePath | None = None,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ):
        colours = {
            "skin": appearance.skin,
            "shirt": appearance.shirt,
            "trousers": appearance.trousers,
            "hair": appearance.hair,
            "shoes": appearance.shoes,
            "eyes": (0.08, 0.06, 0.05),
        }
        # Velodyne-like reflectivity: clothing and skin are moderately reflective.
        reflectivity = {"skin": 0.45, "shirt": 0.5, "trousers": 0.35, "hair": 0.2, "shoes": 0.3, "eyes": 0.2}
        super().__init__(
            instance_id,
            _person_parts(appearance.long_sleeves),
            colours,
            reflectivity,
            path,
            pose,
            appearance.height / 1.72,
        )
        self.appearance = appearance

    def limb_transform(self, limb, walked, speed):
        side = 1.0 if limb.startswith("left") else -1.0
        if speed > 0:
            # Gait: one cycle (two steps) per `cycle` metres; legs swing ~25 degrees with the
            # knee bending on the back swing, arms swing opposite to the legs.
            cycle = 0.8 + 0.5 * speed
            phase = 2 * np.pi * walked / cycle
            swing = np.sin(phase) * side
            hip = min(0.50, 0.25 + 0.2 * speed) * swing
            knee = 0.15 + 0.45 * max(0.0, -np.cos(phase) * side) * min(1.0, speed)
            shoulder = -min(0.45, 0.2 + 0.2 * speed) * swing
            elbow = 0.35 + 0.15 * max(0.0, -swing)
        else:
            hip, knee, shoulder, elbow = 0.0, 0.0, 0.0, 0.25
        hip_joint = np.array([0.0, _LEG_Y * side, _HIP_Z])
        knee_joint = np.array([0.0, _LEG_Y * side, _KNEE_Z])
        shoulder_joint = np.array([0.0, _ARM_Y * side, _SHOULDER_Z])
        elbow_joint = np.array([0.0, _ARM_Y * side, _SHOULDER_Z - _ELBOW_DROP])
        # A positive angle about -y swings a hanging limb forward (+x).
        if limb.endswith("_leg"):
            return _about(_rot_y(-hip), hip_joint)
        if limb.endswith("_shin"):
            return _compose(_about(_rot_y(-hip), hip_joint), _about(_rot_y(knee), knee_joint))
        arm = _about(_rot_y(-shoulder) @ _rot_x(side * 0.08), shoulder_joint)
        if limb.endswith("_arm"):
            return arm
        return _compose(arm, _about(_rot_y(-elbow), elbow_joint))


def _about(rotation: np.ndarray, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a rotation about ``pivot``."""
    return rotation, pivot - rotation @ pivot


def _compose(outer, inner):
    """(R, t) of applying ``inner`` first, then ``outer``."""
    return outer[0] @ inner[0], outer[0] @ inner[1] + outer[1]


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class Cart(Actor):
    """A cart (class "cart") moved along ``path``."""

    class_name = "cart"

    def __init__(
        self,
        instance_id: int,
        path: PolylinePath | None = None,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        colour: tuple[float, float, float] = (0.85, 0.55, 0.15),
    ):
        colours = {"body": colour, "trim": (0.7, 0.7, 0.72), "wheel": (0.05, 0.05, 0.05)}
        reflectivity = {"body": 0.6, "trim": 0.8, "wheel": 0.1}
        super().__init__(instance_id, _cart_parts(), colours, reflectivity, path, pose)


def snapshot(actors: list[Actor], time: float) -> MeshSnapshot:
    """Merge the posed meshes of ``actors`` at ``time`` into one :class:`MeshSnapshot`."""
    vertices, triangles, albedo, reflectivity, instance, bounds = [], [], [], [], [], {}
    offset = 0
    for actor in actors:
        v, t, a, r = actor.mesh_at(time)
        vertices.append(v)
        triangles.append(t + np.uint32(offset))
        albedo.append(a)
        reflectivity.append(r)
        instance.append(np.full(len(t), actor.instance_id, dtype=np.int32))
        bounds[actor.instance_id] = (v.min(axis=0), v.max(axis=0))
        offset += len(v)
    if not actors:
        return MeshSnapshot(
            np.empty((0, 3), np.float32),
            np.empty((0, 3), np.uint32),
            np.empty((0, 3), np.uint8),
            np.empty(0, np.float32),
            np.empty(0, np.int32),
            {},
        )
    return MeshSnapshot(
        np.concatenate(vertices),
        np.concatenate(triangles),
        np.concatenate(albedo),
        np.concatenate(reflectivity),
        np.concatenate(instance),
        bounds,
    )
