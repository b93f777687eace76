"""Cabinet Retrieval: open a drawer, take out the beaker it hides, place it on the mat [SPEC 7].

Rubric: 0.5 once the drawer is open (>= 2/3 of its travel); +0.5 once the beaker stands upright
on the table on the mat, out of the drawer and released by the hand (the episode then ends).
Timeout 120 s.

Scene: a cabinet whose opening faces -y; its drawer runs on a slide joint toward -y (friction
and damping resist it) and carries a transparent beaker. Closed, the drawer's front panel hides
the beaker from every camera: only after opening can the policy see (faintly) where it is.

Randomized per episode (seeded): cabinet position, drawer friction (1-4 N) and damping, beaker
position inside the drawer, beaker mass and friction. None of these shows in the images.

Expert: side power grasps throughout (fingers along +x, palm facing +y). Not yet open: grasp the
vertical drawer handle from -y and pull it along -y. Open: let go, rise, come down beside the
beaker, grasp it, lift it over the drawer wall, carry it to above the mat, lower it to the table
and open the hand. Each step the phase is read from the state (drawer opening, beaker pose, hand
contacts), so a drawer pushed shut or a dropped beaker sends it back to the right phase.
"""
from __future__ import annotations

import mujoco
import numpy as np

from retouch_rl.envs.expert_utils import OPEN, hand_posture, hand_side, reach, rotate_toward, step_toward
from retouch_rl.envs.spec_utils import WORLD_CONAFFINITY, WORLD_CONTYPE, set_contact
from retouch_rl.envs.task import Task, register_task

# Cabinet (m), in the cabinet frame: the front face is the plane y = 0, the inside is y > 0.
INNER_HALF_X, DEPTH, INNER_H, WALL = 0.075, 0.18, 0.18, 0.01
# Drawer: front panel at y in [-PANEL, 0], box of length LENGTH behind it, low walls.
PANEL, LENGTH, DRAWER_HALF_X, DRAWER_WALL_H, FLOOR_Z = 0.01, 0.16, 0.065, 0.03, 0.008
TRAVEL = 0.19  # m, full opening
OPENED = 2.0 / 3.0  # fraction of the travel that counts as open
HANDLE_R, HANDLE_HALF, HANDLE_Z, STANDOFF = 0.018, 0.06, 0.10, 0.045  # vertical handle bar
# Beaker, standing on the drawer floor.
BEAKER_R, BEAKER_HALF = 0.03, 0.07
DEPTH_IN_DRAWER = (0.10, 0.11)  # m behind the front panel
BEAKER_X = (-0.02, 0.02)  # m beside the drawer centre
CABINET_XY = ((0.53, 0.57), (0.06, 0.10))
MAT_OFFSET_X, MAT_R = 0.17, 0.05  # the mat lies this far +x of the open beaker spot, radius
FRICTIONLOSS, DAMPING = (1.0, 4.0), (2.0, 8.0)
MASS_RANGE = (0.1, 0.3)
# Expert.
GRASP_Z = 0.102  # m above the beaker base, where the grasp centre meets it
GRASP_DEPTH = 0.042  # m: the grasp centre lies this far in front of the hand's axis (palmar)
CLEAR_Z = INNER_H + 0.1  # m: the grasp centre this high keeps the whole hand above the cabinet
HOVER_LOW, HOVER_HIGH = (0.35, -0.3), (0.75, 0.3)  # xy box where the hand waits by a fallen beaker
CARRY_BASE_Z = 0.07  # m: the carried beaker's base clears the drawer walls this high
DESCENT_OFFSET = 0.012  # m: the palm comes down this far off the beaker, then closes in
CLOSE = hand_posture(index_mcp=1.5, index_pip=1.5, middle_mcp=1.5, middle_pip=1.5,
                     ring_mcp=1.5, ring_pip=1.5, little_mcp=1.5, little_pip=1.5)
HANDLE_GRASP_Y = 0.012  # grasp centre offset (y) from the handle axis: the palm touches the bar
APPROACH_Y = -0.07


@register_task
class CabinetRetrieval(Task):
    name = "CabinetRetrieval"
    instruction = "open the drawer, take out the beaker and put it on the mat"
    settings = ("standard",)
    timeout_s = 120.0

    # ---- model ---------------------------------------------------------------------------------
    def build(self, spec, cfg):
        # The implicit integrator keeps the Coriolis terms' derivatives, which implicitfast drops:
        # a knocked-over beaker rolling and spinning can diverge under implicitfast.
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
        world = spec.worldbody
        cab = world.add_body(name="cabinet", pos=[0.55, 0.08, 0.0])
        wood = [0.55, 0.42, 0.3, 1]
        x_out = INNER_HALF_X + WALL
        for name, half, pos in (
            ("left", (WALL / 2, DEPTH / 2, INNER_H / 2), (-INNER_HALF_X - WALL / 2, DEPTH / 2, INNER_H / 2)),
            ("right", (WALL / 2, DEPTH / 2, INNER_H / 2), (INNER_HALF_X + WALL / 2, DEPTH / 2, INNER_H / 2)),
            ("back", (x_out, WALL / 2, INNER_H / 2), (0, DEPTH + WALL / 2, INNER_H / 2)),
            ("top", (x_out, (DEPTH + WALL) / 2, 0.0075), (0, (DEPTH + WALL) / 2, INNER_H + 0.0075)),
        ):
            _box(cab, cfg, f"cabinet_{name}", half, pos, wood)
        drawer = cab.add_body(name="drawer")
        j = drawer.add_joint(name="drawer", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -1, 0], range=[0, TRAVEL])
        j.damping = [4.0, 0, 0]
        j.frictionloss = 2.0
        panel_h = INNER_H - 0.004
        _box(drawer, cfg, "drawer_front", (INNER_HALF_X - 0.002, PANEL / 2, panel_h / 2),
             (0, -PANEL / 2, 0.002 + panel_h / 2), [0.62, 0.5, 0.36, 1], mass=0.3)
        inner = [0.6, 0.55, 0.5, 1]
        _box(drawer, cfg, "drawer_floor", (DRAWER_HALF_X, LENGTH / 2, (FLOOR_Z - 0.002) / 2),
             (0, LENGTH / 2, 0.002 + (FLOOR_Z - 0.002) / 2), inner, mass=0.1)
        wall_z = FLOOR_Z + DRAWER_WALL_H / 2
        for s in (-1, 1):
            _box(drawer, cfg, f"drawer_side_{'lr'[s > 0]}", (0.003, LENGTH / 2, DRAWER_WALL_H / 2),
                 (s * DRAWER_HALF_X, LENGTH / 2, wall_z), inner, mass=0.02)
        _box(drawer, cfg, "drawer_back", (DRAWER_HALF_X, 0.003, DRAWER_WALL_H / 2), (0, LENGTH, wall_z), inner,
             mass=0.02)
        handle_y = -PANEL - STANDOFF
        h = drawer.add_geom(name="drawer_handle", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                            size=[HANDLE_R, HANDLE_HALF, 0], pos=[0, handle_y, HANDLE_Z],
                            rgba=[0.75, 0.75, 0.78, 1], mass=0.05)
        set_contact(h, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        for s in (-1, 1):
            _box(drawer, cfg, f"drawer_post_{'bt'[s > 0]}", (0.006, STANDOFF / 2, 0.006),
                 (0, -PANEL - STANDOFF / 2, HANDLE_Z + s * (HANDLE_HALF - 0.006)), [0.75, 0.75, 0.78, 1], mass=0.01)
        drawer.add_site(name="drawer_handle", pos=[0, handle_y, HANDLE_Z], size=[0.003, 0, 0], group=5)
        spec.add_exclude(bodyname1="cabinet", bodyname2="drawer")  # the drawer runs inside its carcass
        beaker = world.add_body(name="beaker", pos=[0.55, 0.08 + 0.1, FLOOR_Z + BEAKER_HALF])
        beaker.add_freejoint(name="beaker")
        g = beaker.add_geom(name="beaker", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[BEAKER_R, BEAKER_HALF, 0],
                            rgba=[0.75, 0.88, 0.95, 0.25], mass=0.2)
        set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=4)
        mat = world.add_body(name="mat", pos=[0.7, 0.0, 0.0])
        mat.add_geom(name="mat", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[MAT_R, 0.0005, 0], pos=[0, 0, 0.0005],
                     rgba=[0.2, 0.6, 0.3, 1], contype=0, conaffinity=0, mass=0.0)

    def bind(self, sim):
        m = sim.model
        self.cabinet = sim.body_id("cabinet")
        self.drawer = sim.body_id("drawer")
        self.joint = sim.joint_id("drawer")
        self.dq_adr = int(m.jnt_qposadr[self.joint])
        self.dof = int(m.jnt_dofadr[self.joint])
        self.handle_site = sim.site_id("drawer_handle")
        self.handle_geom = sim.geom_id("drawer_handle")
        self.beaker = sim.body_id("beaker")
        self.beaker_geom = sim.geom_id("beaker")
        self.qadr = int(m.jnt_qposadr[sim.joint_id("beaker")])
        self.mat = sim.body_id("mat")
        self.table = sim.geom_id("table")
        self.inertia_per_kg = m.body_inertia[self.beaker] / m.body_mass[self.beaker]
        robot = [b for b in range(m.nbody) if m.body_rootid[b] == m.body("arm_base").id and b >= m.body("hand").id]
        self.hand_geom = np.isin(m.geom_bodyid, robot)

    def reset(self, sim, rng):
        super().reset(sim, rng)
        m, d = sim.model, sim.data
        cx, cy = rng.uniform(*CABINET_XY[0]), rng.uniform(*CABINET_XY[1])
        m.body_pos[self.cabinet] = [cx, cy, 0.0]
        m.dof_frictionloss[self.dof] = rng.uniform(*FRICTIONLOSS)
        m.dof_damping[self.dof] = rng.uniform(*DAMPING)
        d.qpos[self.dq_adr] = 0.0
        bx = cx + rng.uniform(*BEAKER_X)
        by = cy + rng.uniform(*DEPTH_IN_DRAWER)
        d.qpos[self.qadr: self.qadr + 7] = [bx, by, FLOOR_Z + BEAKER_HALF, 1, 0, 0, 0]
        mass = rng.uniform(*MASS_RANGE)
        m.body_mass[self.beaker] = mass
        m.body_inertia[self.beaker] = self.inertia_per_kg * mass
        m.geom_friction[self.beaker_geom, 0] = rng.uniform(0.8, 1.2)
        # The mat: beside where the beaker comes out, clear of the open drawer.
        m.body_pos[self.mat] = [bx + MAT_OFFSET_X, by - TRAVEL, 0.0]

    # ---- state ---------------------------------------------------------------------------------
    def opening(self, sim) -> float:
        """Drawer opening, m (0 closed, ``TRAVEL`` fully out)."""
        return float(sim.data.qpos[self.dq_adr])

    def base_height(self, sim) -> float:
        return float(sim.data.xpos[self.beaker][2] - BEAKER_HALF)

    def tilt(self, sim) -> float:
        return float(np.arccos(np.clip(sim.data.xmat[self.beaker][8], -1, 1)))

    def _touching(self, sim, geom: int) -> tuple[int, bool]:
        """(distinct hand bodies touching ``geom``, whether the table touches it)."""
        d, m = sim.data, sim.model
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        other = np.where(g1 == geom, g2, np.where(g2 == geom, g1, -1))
        other = other[other >= 0]
        hand = other[self.hand_geom[other]]
        return len(set(m.geom_bodyid[hand].tolist())), bool((other == self.table).any())

    def beaker_contacts(self, sim) -> int:
        return self._touching(sim, self.beaker_geom)[0]

    def on_mat(self, sim) -> bool:
        """Upright on the table, within the mat, out of the drawer, not touched by the hand."""
        hand, table = self._touching(sim, self.beaker_geom)
        dist = np.linalg.norm(sim.data.xpos[self.beaker][:2] - sim.data.xpos[self.mat][:2])
        return bool(table and hand == 0 and self.tilt(sim) < 0.2 and dist < MAT_R and self.base_height(sim) < 0.005)

    # ---- rubric --------------------------------------------------------------------------------
    def evaluate(self, sim):
        opened = self.opening(sim) >= OPENED * TRAVEL
        placed = self.on_mat(sim)
        got_open = opened or self.status.rubric.get("opened", False)
        credit = 0.5 * got_open + 0.5 * placed
        return self.award(credit, success=placed, opened=opened, placed=placed)

    # ---- expert --------------------------------------------------------------------------------
    def _in_hand(self, sim, pos) -> np.ndarray:
        d = sim.data
        r = d.xmat[sim.ik.hand_body].reshape(3, 3)
        return r.T @ (pos - d.xpos[sim.ik.hand_body])

    def beaker_held(self, sim) -> bool:
        """Gripped: several hand bodies touch it and it sits in front of the palm."""
        rel = self._in_hand(sim, sim.data.xpos[self.beaker])
        return self.beaker_contacts(sim) >= 3 and abs(rel[0] - GRASP_DEPTH) < 0.02 and abs(rel[1]) < 0.06

    def handle_held(self, sim) -> bool:
        """The hand is closed around the handle (touching it, the bar between palm and fingers)."""
        rel = self._in_hand(sim, sim.data.site_xpos[self.handle_site])
        closed = sim.proprio[10:].mean() > 0.7
        in_palm = abs(rel[0] - GRASP_DEPTH + HANDLE_GRASP_Y) < 0.025 and abs(rel[1]) < 0.04
        return closed and in_palm and self._touching(sim, self.handle_geom)[0] >= 2

    def expert(self, sim, blind=None):
        d = sim.data
        g = d.site_xpos[sim.grasp_site].copy()
        rot = rotate_toward(d.xmat[sim.ik.hand_body].reshape(3, 3), hand_side(), 0.08)
        beaker = d.xpos[self.beaker].copy()
        if self.tilt(sim) > 0.6:  # knocked over (it cannot be set upright): hover clear of it
            clear = np.array([*np.clip(beaker[:2] - [0.0, 0.12], HOVER_LOW, HOVER_HIGH), 0.3])  # it may roll away
            return reach(sim, sim.grasp_site, step_toward(g, clear, 0.01), OPEN, rot)
        if self.beaker_held(sim):
            return self._carry(sim, g, beaker, rot)
        out = beaker[1] < d.xpos[self.cabinet][1] - BEAKER_R - 0.02
        if self.opening(sim) >= TRAVEL - 0.01 or (out and self.opening(sim) >= OPENED * TRAVEL):
            return self._take_beaker(sim, g, beaker, rot)
        return self._open_drawer(sim, g, rot)

    def _open_drawer(self, sim, g, rot):
        handle = sim.data.site_xpos[self.handle_site].copy()
        grasp = handle + np.array([0.0, HANDLE_GRASP_Y, 0.0])
        if self.handle_held(sim):
            goal = g + np.array([0.0, -(TRAVEL - self.opening(sim)) - 0.005, 0.0])
            return reach(sim, sim.grasp_site, step_toward(g, goal, 0.004), CLOSE, rot)
        pre = grasp + np.array([0.0, APPROACH_Y, 0.0])
        return self._side_approach(sim, g, grasp, pre, rot, HANDLE_HALF, above=pre + [0.0, 0.0, 0.04])

    def _take_beaker(self, sim, g, beaker, rot):
        base_z = beaker[2] - BEAKER_HALF
        grasp = np.array([beaker[0], beaker[1], base_z + GRASP_Z])
        # Near the handle still (just let go of it): rise before travelling over the drawer front.
        handle = sim.data.site_xpos[self.handle_site]
        if np.linalg.norm((g - handle)[:2]) < 0.06 and g[2] < INNER_H + 0.06:
            return reach(sim, sim.grasp_site, step_toward(g, [g[0], g[1], INNER_H + 0.08], 0.008), OPEN, rot)
        pre = grasp + np.array([0.0, -DESCENT_OFFSET, 0.0])
        above = pre + np.array([0.0, 0.0, 0.12])
        return self._side_approach(sim, g, grasp, pre, rot, BEAKER_HALF, above=above)

    def _side_approach(self, sim, g, grasp, pre, rot, half, above=None):
        """Open hand to ``pre`` (via ``above`` if given, else from the side), then onto ``grasp``; close."""
        site = sim.grasp_site
        hand_now = sim.data.xmat[sim.ik.hand_body].reshape(3, 3)
        aligned = np.abs(hand_now - hand_side()).max() < 0.1
        if above is None:
            above = np.array([pre[0], pre[1], grasp[2] + half + 0.12])
        if np.linalg.norm(g - grasp) < 0.006:
            return reach(sim, site, grasp, CLOSE, rot)
        if self._over_cabinet(sim, g):  # e.g. a DAgger state: rise clear of the carcass, then leave it
            up = g[2] < CLEAR_Z - 0.01
            goal = np.array([g[0], g[1], CLEAR_Z]) if up else np.array([above[0], above[1], CLEAR_Z])
            return reach(sim, site, step_toward(g, goal, 0.012), OPEN, rot)
        fingers_open = np.abs(sim.proprio[6:] - OPEN).max() < 0.3
        # Generous corridors: the arm sags up to ~1 cm under load, and a phase must not flicker.
        if aligned and fingers_open and _near_segment(g, pre, grasp, 0.02):
            return reach(sim, site, step_toward(g, grasp, 0.004), OPEN, rot)
        if aligned and fingers_open and _near_segment(g, above, pre, 0.025):
            return reach(sim, site, step_toward(g, pre, 0.008), OPEN, rot)
        if not fingers_open:  # let go first, where the hand is
            return reach(sim, site, g, OPEN, rot)
        low = g[2] < above[2] - 0.02 and np.linalg.norm((g - above)[:2]) > 0.02
        goal = np.array([g[0], g[1], above[2]]) if low else above
        return reach(sim, site, step_toward(g, goal, 0.012), OPEN, rot)

    def _over_cabinet(self, sim, g) -> bool:
        """The hand is above the carcass, at a height where moving could hit its top."""
        c = sim.data.xpos[self.cabinet]
        x_overlap = g[0] - 0.12 < c[0] + INNER_HALF_X + WALL and g[0] + 0.1 > c[0] - INNER_HALF_X - WALL
        return bool(x_overlap and g[1] > c[1] - 0.03 and g[2] > INNER_H - 0.05)

    def _carry(self, sim, g, beaker, rot):
        """Lift the held beaker over the drawer wall, carry it over the mat, lower it, let go."""
        site = sim.grasp_site
        mat = sim.data.xpos[self.mat]
        base_z = beaker[2] - BEAKER_HALF
        lateral = np.linalg.norm((beaker - mat)[:2])
        if lateral < 0.006:
            if base_z < 0.002 and self._touching(sim, self.beaker_geom)[1]:
                return reach(sim, site, g, OPEN, rot)  # standing on the mat: let go
            return reach(sim, site, step_toward(g, g + [0, 0, -base_z - 0.003], 0.004), CLOSE, rot)
        if base_z < CARRY_BASE_Z - 0.01 and lateral > 0.02:
            return reach(sim, site, step_toward(g, g + [0, 0, CARRY_BASE_Z - base_z], 0.005), CLOSE, rot)
        goal = g + np.array([mat[0] - beaker[0], mat[1] - beaker[1], CARRY_BASE_Z - base_z])
        return reach(sim, site, step_toward(g, goal, 0.006), CLOSE, rot)


def _box(body, cfg, name, half, pos, rgba, mass=None):
    kw = {} if mass is None else {"mass": mass}
    g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos),
                      rgba=list(rgba), **kw)
    set_contact(g, cfg, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY | 2 | 4, condim=3)
    return g


def _near_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether point ``p`` lies within ``tol`` of the segment ``a``-``b``."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab))) < tol
