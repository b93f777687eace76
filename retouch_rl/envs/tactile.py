"""Fingertip tactile pads: 120 taxels per finger, a 3-D force per taxel, in newtons [SPEC 1].

Building (``add_tactile_pad``): each fingertip carries a spherical collision pad and a MuJoCo
``tactile`` sensor on the builtin ``wedge`` mesh (12 x 10 taxels), whose skin sits 0.5 mm proud of
the pad so that a press lights many taxels. The sensor gives the *shape* of the pressure map
(per-taxel penetration depth); it is geometry, not force.

Reading (``TaxelForceReader``): the *magnitude* and the shear come from the solver
(``mj_contactForce``) for every contact on the pad, rotated into the pad frame and spread over the
taxels in proportion to depth; when several contacts share a pad each is weighted by depth times a
Gaussian around its contact point, and a contact that lights no taxel falls back to the Gaussian
alone. The taxel forces of a pad therefore sum to its contact force exactly.

Pad frame: z is the inward normal (a press gives +fz), x runs along the finger toward its base
(increasing row), y = z cross x. Taxels are in the layout order of ``retouch_rl.layout``:
``j = row * 10 + col``, row 0 at the distal tip, col 0 on the pad's left (seen from outside,
fingertip up).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from retouch_rl.schema import FINGERS, TAXELS_PER_FINGER
from retouch_rl.envs.spec_utils import FINGER_CONAFFINITY, FINGER_CONTYPE, mat_to_quat, quat_to_mat, set_contact

PAD_RADIUS = 0.0095  # m, collision sphere of the fingertip pad
SKIN_OFFSET = 0.0005  # m, taxel skin proud of the pad surface
WEDGE_PARAMS = (12, 10, 50.0, 40.0, 0.0)  # rows, cols, fov (deg), fov (deg), gamma -> 120 taxels


def pad_name(finger: str) -> str:
    return f"{finger}_pad"


@lru_cache(maxsize=None)
def _wedge_mesh_frame(scale: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Where MuJoCo re-centres the wedge mesh on compile: ``(mesh_pos, mesh_quat)``.

    The sensor places the *compiled* (re-centred) vertices in its geom's frame, so the frame geom
    must sit at this offset from the sphere the wedge was generated on.
    """
    spec = mujoco.MjSpec()
    mesh = spec.add_mesh(name="probe")
    mesh.make_wedge(resolution=list(WEDGE_PARAMS[:2]), fov=list(WEDGE_PARAMS[2:4]), gamma=WEDGE_PARAMS[4])
    mesh.scale = [scale] * 3
    model = spec.compile()
    return tuple(model.mesh_pos[0]), tuple(model.mesh_quat[0])


def add_tactile_pad(spec: mujoco.MjSpec, body, finger: str, center, pad_quat, cfg) -> None:
    """Add finger ``finger``'s pad, its taxel sensor and its frame site to ``body``.

    ``center`` is the pad sphere's centre and ``pad_quat`` the pad frame in ``body`` coordinates:
    the pad's outward normal is ``-z`` of that frame and its distal direction ``-x``.
    """
    name = pad_name(finger)
    pad = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[PAD_RADIUS, 0, 0],
                        pos=list(center), rgba=[0.85, 0.55, 0.35, 1.0], mass=0.004)
    set_contact(pad, cfg, contype=FINGER_CONTYPE, conaffinity=FINGER_CONAFFINITY, condim=4)
    body.add_site(name=f"{name}_frame", pos=list(center), quat=list(pad_quat), size=[0.001, 0, 0],
                  group=5)
    scale = PAD_RADIUS + SKIN_OFFSET
    mesh = spec.add_mesh(name=f"{name}_taxels")
    mesh.make_wedge(resolution=list(WEDGE_PARAMS[:2]), fov=list(WEDGE_PARAMS[2:4]), gamma=WEDGE_PARAMS[4])
    mesh.scale = [scale] * 3
    mesh_pos, mesh_quat = _wedge_mesh_frame(scale)
    # Frame geom of the sensor: pad frame composed with the mesh's re-centring transform. It has no
    # mass and no collisions; it only tells the sensor where the taxels are.
    r_pad = quat_to_mat(pad_quat)
    pos = np.asarray(center) + r_pad @ np.asarray(mesh_pos)
    quat = mat_to_quat(r_pad @ quat_to_mat(mesh_quat))
    body.add_geom(name=f"{name}_skin", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.001, 0, 0],
                  pos=list(pos), quat=list(quat), contype=0, conaffinity=0, group=5, mass=0.0)
    sensor = spec.add_sensor(name=f"{name}_tactile", type=mujoco.mjtSensor.mjSENS_TACTILE)
    sensor.objtype = mujoco.mjtObj.mjOBJ_MESH
    sensor.objname = f"{name}_taxels"
    sensor.reftype = mujoco.mjtObj.mjOBJ_GEOM
    sensor.refname = f"{name}_skin"


@dataclass
class _Pad:
    geom: int
    site: int
    sensor_adr: int
    order: np.ndarray  # (120,) sensor vertex index of each layout taxel
    taxel_pos: np.ndarray  # (120, 3) taxel positions in the pad frame, layout order


class TaxelForceReader:
    """Computes the ``(5, 120, 3)`` taxel-force frame of a compiled model's pads.

    Call ``read(data)`` after a physics step whose sensors were enabled (the env enables them on
    the last substep of each control step only: taxel forces are a control-rate signal).
    """

    def __init__(self, model: mujoco.MjModel, sigma: float = 0.003):
        self.model = model
        self.sigma = float(sigma)
        self.pads = [self._pad(model, f) for f in FINGERS]
        self.geom_finger = np.full(model.ngeom, -1, dtype=np.int64)
        for i, p in enumerate(self.pads):
            self.geom_finger[p.geom] = i
        self._force6 = np.zeros(6)

    @staticmethod
    def _pad(model: mujoco.MjModel, finger: str) -> _Pad:
        name = pad_name(finger)
        geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{name}_frame")
        sensor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{name}_tactile")
        skin = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{name}_skin")
        if min(geom, site, sensor, skin) < 0:
            raise ValueError(f"model has no complete tactile pad for finger {finger!r} ({name})")
        mesh = int(model.sensor_objid[sensor])
        n = int(model.mesh_vertnum[mesh])
        if n != TAXELS_PER_FINGER:
            raise ValueError(f"pad {name}: expected {TAXELS_PER_FINGER} taxels, the mesh has {n}")
        vert = model.mesh_vert[model.mesh_vertadr[mesh]: model.mesh_vertadr[mesh] + n].astype(np.float64)
        # Taxel positions, body frame -> pad frame (read from the compiled model: the mesh is
        # re-centred on compile).
        in_body = vert @ quat_to_mat(model.geom_quat[skin]).T + model.geom_pos[skin]
        r_site = quat_to_mat(model.site_quat[site])
        pos = (in_body - model.site_pos[site]) @ r_site
        order = _layout_order(pos)
        return _Pad(geom, site, int(model.sensor_adr[sensor]), order, pos[order])

    def depth(self, data: mujoco.MjData) -> np.ndarray:
        """``(5, 120)`` taxel penetration depth (m), layout order."""
        # Channel 0 of the sensor is a signed pseudo-pressure, monotone in depth; its magnitude is
        # all that is used (as relative weights).
        return np.abs(np.stack([data.sensordata[p.sensor_adr: p.sensor_adr + TAXELS_PER_FINGER][p.order] for p in self.pads]))

    def pad_contacts(self, data: mujoco.MjData):
        """Contacts on the pads: list of ``(finger, force (3,) in the pad frame, point (3,) in the pad frame)``."""
        out = []
        ncon = data.ncon
        if ncon == 0:
            return out
        g1 = self.geom_finger[data.contact.geom1[:ncon]]
        g2 = self.geom_finger[data.contact.geom2[:ncon]]
        for i in np.flatnonzero((g1 >= 0) | (g2 >= 0)):
            mujoco.mj_contactForce(self.model, data, int(i), self._force6)
            frame = data.contact.frame[i].reshape(3, 3)
            f_on_geom2 = frame.T @ self._force6[:3]  # the contact normal points from geom1 to geom2
            for finger, sign in ((g1[i], -1.0), (g2[i], 1.0)):
                if finger < 0:
                    continue
                p = self.pads[finger]
                r = data.site_xmat[p.site].reshape(3, 3)
                point = r.T @ (data.contact.pos[i] - data.site_xpos[p.site])
                out.append((int(finger), r.T @ (sign * f_on_geom2), point))
        return out

    def read(self, data: mujoco.MjData) -> np.ndarray:
        """``(5, 120, 3)`` float32 taxel forces (N) in each pad's frame, layout order."""
        frame = np.zeros((len(self.pads), TAXELS_PER_FINGER, 3))
        contacts = self.pad_contacts(data)
        if not contacts:
            return frame.astype(np.float32)
        depth = self.depth(data)
        by_finger: dict[int, list] = {}
        for finger, force, point in contacts:
            by_finger.setdefault(finger, []).append((force, point))
        for finger, items in by_finger.items():
            forces = np.stack([f for f, _ in items])  # (K, 3)
            weights = self._weights(self.pads[finger].taxel_pos, depth[finger], np.stack([p for _, p in items]))
            frame[finger] = weights.T @ forces  # (120, K) @ (K, 3)
        return frame.astype(np.float32)

    def _weights(self, taxel_pos: np.ndarray, depth: np.ndarray, points: np.ndarray) -> np.ndarray:
        """``(K, 120)`` spreading weights of K contacts, each row summing to 1."""
        if len(points) == 1 and depth.sum() > 0:
            return (depth / depth.sum())[None]
        d2 = ((taxel_pos[None] - points[:, None]) ** 2).sum(-1)  # (K, 120)
        gauss = np.exp(-0.5 * d2 / self.sigma**2) + 1e-300
        w = gauss * depth[None]
        empty = w.sum(1) <= 0
        w[empty] = gauss[empty]
        return w / w.sum(1, keepdims=True)


def _layout_order(pos: np.ndarray, rows: int = 12, cols: int = 10) -> np.ndarray:
    """Sensor vertex index of each layout taxel, from taxel positions in the pad frame.

    Rows are ordered from the tip (most negative x) to the base; within a row, columns run from
    the pad's left (+y, seen from outside with the fingertip up) to its right.
    """
    along = np.arctan2(pos[:, 0], -pos[:, 2])  # angle along the finger
    across = np.arctan2(pos[:, 1], -pos[:, 2])
    by_row = np.argsort(along, kind="stable").reshape(rows, cols)
    order = [r[np.argsort(-across[r], kind="stable")] for r in by_row]
    return np.concatenate(order)
