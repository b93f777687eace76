"""Fingertip tactile pads: 120 taxels per finger, a 3-D force per taxel, in newtons [SPEC 1].

Building (``add_tactile_pad``): each fingertip carries a spherical collision pad and a MuJoCo
``tactile`` sensor on the builtin ``wedge`` mesh (12 x 10 taxels), whose skin sits 0.5 mm proud of
the pad so that a press lights many taxels. The sensor reports, per taxel, its penetration depth
and its local sliding speed (two unsigned channels); it is geometry, not force.

Reading (``TaxelForceReader``): contact mechanics per taxel, balanced against the solver.

| quantity | per taxel j of a contact with normal force N, friction T (2-D), spin moment M |
|---|---|
| pressure weight | ``w_j`` = depth_j / sum(depth), times a Gaussian round the contact point when a pad has several contacts |
| normal force | ``n_j = N w_j`` along the contact normal: its own penetration |
| local slip | ``u_j = delta + theta * (normal x rho_j)``: the elastic skin's tangential displacement under a rigid slip ``delta`` and twist ``theta`` of the object, ``rho_j`` the taxel's place in the contact plane |
| tangential force | ``t_j = u_j`` where the taxel sticks, ``mu n_j u_j / abs(u_j)`` where it slips |
| stick or slip | a taxel slips when ``abs(u_j) > mu n_j``, or when the sensor's slip channels read more than ``slip_speed`` there |

``delta`` and ``theta`` are solved (a small active-set iteration) so that the taxel forces add up to
the solver's contact force ``N normal + T`` and its spin moment ``M`` (``mj_contactForce``): the
pad's sum equals the solver's force to float precision. Because the edge of a contact carries
little pressure, its taxels reach their friction limit first: under a growing tangential load the
rim slips while the centre still sticks (Cattaneo-Mindlin partial slip), before the whole contact
slides. The shear field therefore varies across a pad, and it turns round the centre under a twist.

Pad frame: z is the inward normal (a press gives +fz), x runs along the finger toward its base
(increasing row), y = z cross x. Taxels are in the layout order of ``retouch_rl.layout``:
``j = row * 10 + col``, row 0 at the distal tip, col 0 on the pad's left (seen from outside,
fingertip up).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np
from numba import njit

from retouch_rl.envs.spec_utils import FINGER_CONAFFINITY, FINGER_CONTYPE, mat_to_quat, quat_to_mat, set_contact
from retouch_rl.schema import FINGERS, TAXELS_PER_FINGER

PAD_RADIUS = 0.0095  # m, collision sphere of the fingertip pad
SKIN_OFFSET = 0.0005  # m, taxel skin proud of the pad surface
WEDGE_PARAMS = (12, 10, 50.0, 40.0, 0.0)  # rows, cols, fov (deg), fov (deg), gamma -> 120 taxels


def pad_name(finger: str) -> str:
    return f"{finger}_pad"


@cache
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
    the last substep of each control step only: taxel forces are a control-rate signal). After a
    read, ``slip`` is the ``(5, 120)`` map of slipping taxels and ``slip_share`` the ``(5,)``
    share of each pad's loaded taxels that slip.
    """

    def __init__(self, model: mujoco.MjModel, sigma: float = 0.003, slip_speed: float = 0.005):
        self.model = model
        self.sigma = float(sigma)
        self.slip_speed = float(slip_speed)
        self.pads = [self._pad(model, f) for f in FINGERS]
        self.geom_finger = np.full(model.ngeom, -1, dtype=np.int64)
        for i, p in enumerate(self.pads):
            self.geom_finger[p.geom] = i
        n = TAXELS_PER_FINGER
        self._depth_idx = np.stack([p.sensor_adr + p.order for p in self.pads])  # (5, 120) into sensordata
        self._taxel_pos = np.stack([p.taxel_pos for p in self.pads])  # (5, 120, 3)
        self._sites = np.array([p.site for p in self.pads])
        self._slip_idx = (self._depth_idx + n, self._depth_idx + 2 * n)
        self._force6 = np.zeros(6)
        self.slip = np.zeros((len(self.pads), n), dtype=bool)
        self.slip_share = np.zeros(len(self.pads))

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
        return np.abs(data.sensordata[self._depth_idx])

    def slip_speed_map(self, data: mujoco.MjData) -> np.ndarray:
        """``(5, 120)`` local sliding speed (m/s) from the sensor's two unsigned slip channels."""
        return np.hypot(data.sensordata[self._slip_idx[0]], data.sensordata[self._slip_idx[1]])

    def read(self, data: mujoco.MjData) -> np.ndarray:
        """``(5, 120, 3)`` float32 taxel forces (N) in each pad's frame, layout order."""
        frame = np.zeros((len(self.pads), TAXELS_PER_FINGER, 3))
        self.slip[:] = False
        ncon = data.ncon
        con = data.contact
        g1 = self.geom_finger[con.geom1[:ncon]]
        g2 = self.geom_finger[con.geom2[:ncon]]
        idx = np.flatnonzero(((g1 >= 0) | (g2 >= 0)) & (con.efc_address[:ncon] >= 0))
        if len(idx) == 0:
            self.slip_share = np.zeros(len(self.pads))
            return frame.astype(np.float32)
        force = np.empty((len(idx), 6))
        for r, i in enumerate(idx):
            mujoco.mj_contactForce(self.model, data, int(i), force[r])
        lit = np.zeros_like(self.slip)
        _taxel_forces(
            g1[idx], g2[idx], con.frame[idx], con.pos[idx], con.dim[idx], con.friction[idx, 0], force,
            data.site_xmat[self._sites], data.site_xpos[self._sites], self.depth(data), self.slip_speed_map(data),
            self._taxel_pos, self.sigma, self.slip_speed, frame, self.slip, lit,
        )
        counts = lit.sum(1)
        self.slip_share = np.where(counts > 0, self.slip.sum(1) / np.maximum(counts, 1), 0.0)
        return frame.astype(np.float32)

    def normal_force_between(self, data: mujoco.MjData, a: np.ndarray, b: np.ndarray | None = None) -> float:
        """Total normal force (N) of the contacts between the geoms in mask ``a`` and those in mask
        ``b`` (``None``: any geom)."""
        ncon = data.ncon
        if ncon == 0:
            return 0.0
        g1, g2 = data.contact.geom1[:ncon], data.contact.geom2[:ncon]
        hit = (a[g1] & b[g2]) | (a[g2] & b[g1]) if b is not None else (a[g1] | a[g2])
        total = 0.0
        for i in np.flatnonzero(hit & (data.contact.efc_address[:ncon] >= 0)):
            mujoco.mj_contactForce(self.model, data, int(i), self._force6)
            total += self._force6[0]
        return float(total)


@njit(cache=True)
def _taxel_forces(pad1, pad2, con_frame, con_pos, con_dim, con_mu, con_force, site_mat, site_pos, depth, slip_speed,
                  taxel_pos, sigma, slip_limit, frame, slip, lit):
    """Adds the taxel forces of pad contacts to ``frame`` (5, 120, 3) and marks ``slip`` and
    ``lit`` (5, 120): the taxels that slip, and those carrying over 1 % of a mean share.

    Per contact (solver frame rows: normal from geom 1 to geom 2, two tangents; ``con_force`` its
    ``mj_contactForce``) and per pad it touches (``pad1``/``pad2``: the finger of geom 1/2 or -1):
    pressure weights, normal forces, then the stick/slip solve (module docstring)."""
    n_con = pad1.shape[0]
    j_all = depth.shape[1]
    for c in range(n_con):
        for side in range(2):
            f = pad1[c] if side == 0 else pad2[c]
            if f < 0:
                continue
            sign = -1.0 if side == 0 else 1.0  # geom 1 feels the opposite of geom 2
            shared = 0
            for cc in range(n_con):
                shared += (pad1[cc] == f) + (pad2[cc] == f)
            r = site_mat[f].reshape(3, 3)
            axes = con_frame[c].reshape(3, 3) @ r  # rows: the solver's axes in the pad frame
            normal = sign * axes[0]  # the direction the normal force pushes the pad
            point = (con_pos[c] - site_pos[f]) @ r
            big_n = con_force[c, 0]
            spin = con_force[c, 3] if con_dim[c] >= 4 else 0.0
            n = big_n * _pressure_weights(depth[f], taxel_pos[f], point, shared > 1, sigma)
            idx = np.nonzero(n > 1e-9 * max(big_n, 1e-12))[0]
            m = idx.shape[0]
            r0, r1, cap = np.empty(m), np.empty(m), np.empty(m)
            slipping = np.zeros(m, dtype=np.bool_)
            for i in range(m):
                d = taxel_pos[f, idx[i]] - point
                r0[i] = d @ axes[1]
                r1[i] = d @ axes[2]
                cap[i] = con_mu[c] * n[idx[i]]
                slipping[i] = slip_speed[f, idx[i]] > slip_limit
            t0, t1 = _stick_slip(n[idx], r0, r1, cap, slipping, sign * con_force[c, 1], sign * con_force[c, 2],
                                 sign * spin)
            for i in range(m):
                j = idx[i]
                frame[f, j] += n[j] * normal + t0[i] * axes[1] + t1[i] * axes[2]
                if n[j] > 0.01 * big_n / j_all:
                    lit[f, j] = True
                    slip[f, j] |= slipping[i]


@njit(cache=True)
def _pressure_weights(depth, pos, point, shared, sigma):
    """``(120,)`` share of a contact's normal force per taxel, summing to 1: its penetration depth;
    times a Gaussian round the contact point when the pad carries several contacts; the Gaussian
    alone when no taxel has depth."""
    j_all = depth.shape[0]
    gauss = np.empty(j_all)
    for j in range(j_all):
        d = pos[j] - point
        gauss[j] = np.exp(-0.5 * (d @ d) / sigma**2) + 1e-300
    w = depth * gauss if shared else depth.copy()
    if w.sum() <= 0:
        w = gauss
    return w / w.sum()


@njit(cache=True)
def _stick_slip(n, r0, r1, cap, slipping, f0, f1, spin, iters=20):
    """Tangential forces ``(t0, t1)`` of one contact's loaded taxels, and ``slipping`` updated.

    The skin under a rigid slip ``delta`` and twist ``theta`` is displaced by
    ``u = delta + theta * (-r1, r0)``; sticking taxels carry ``u``, slipping ones ``cap`` along
    it. An active-set iteration: solve ``delta, theta`` so the sticking taxels carry what the
    slipping ones leave of the solver's force ``(f0, f1)`` and ``spin``; taxels past their cap
    start to slip; repeat until none does."""
    m = n.shape[0]
    fnorm = max(np.sqrt(f0 * f0 + f1 * f1), 1e-300)
    fb0, fb1 = f0 / fnorm, f1 / fnorm  # a slip direction where the skin has none of its own
    d0, d1 = np.full(m, fb0), np.full(m, fb1)
    u0, u1 = np.zeros(m), np.zeros(m)
    for _ in range(iters):
        # What the sticking taxels must carry.
        b0, b1, bm = f0, f1, spin
        cnt = p0 = p1 = q = 0.0
        for i in range(m):
            if slipping[i]:
                s0, s1 = cap[i] * d0[i], cap[i] * d1[i]
                b0 -= s0
                b1 -= s1
                bm -= r0[i] * s1 - r1[i] * s0
            else:
                cnt += 1.0
                p0 += r0[i]
                p1 += r1[i]
                q += r0[i] * r0[i] + r1[i] * r1[i]
        if cnt == 0.0:
            break
        # [[cnt, 0, -p1], [0, cnt, p0], [-p1, p0, q]] (delta0, delta1, theta) = (b0, b1, bm), in
        # closed form; a lone sticking taxel cannot twist (q = |p|^2 / cnt): the floor keeps theta finite.
        theta = (bm + (p1 * b0 - p0 * b1) / cnt) / max(q - (p0 * p0 + p1 * p1) / cnt, 1e-9)
        delta0, delta1 = (b0 + p1 * theta) / cnt, (b1 - p0 * theta) / cnt
        changed = False
        for i in range(m):
            u0[i] = delta0 - theta * r1[i]
            u1[i] = delta1 + theta * r0[i]
            un = np.sqrt(u0[i] * u0[i] + u1[i] * u1[i])
            if un > 1e-15:
                d0[i], d1[i] = u0[i] / un, u1[i] / un
            if not slipping[i] and un > cap[i]:
                slipping[i] = True
                changed = True
        if not changed:
            break
    t0, t1 = np.empty(m), np.empty(m)
    for i in range(m):
        if slipping[i]:
            t0[i], t1[i] = cap[i] * d0[i], cap[i] * d1[i]
        else:
            t0[i], t1[i] = u0[i], u1[i]
    # Whatever still differs from the solver's force (every taxel slipping, or the last directions
    # moved) is spread over the pressure, so the pad's sum equals the solver's force.
    e0, e1 = f0 - t0.sum(), f1 - t1.sum()
    share = n / n.sum()
    return t0 + e0 * share, t1 + e1 * share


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
