"""The tissue suite's scene: a deformable phantom membrane with a lesion, a grasper and scissors.

The platform (:class:`~tdhd_rl.envs.scene.PlatformScene`) with the tissue suite's objects. Model
(true scale, the simulation runs at ``SIM_SCALE`` x like every scene):

- **Phantom.** A square mass-spring membrane (PyBullet soft body, ``loadSoftBody`` with
  structural and bending springs) lying on the rigid pad, its border anchored to the pad. It
  deforms under traction: lifting the lesion tents it, and the tent moves what the scissors
  must cut.
- **Lesion.** A small stiff nodule (a rigid box, colour close to the membrane's: limited
  contrast) lying on the membrane at a random place. Its *connections* to the phantom are
  ``connections`` soft-body anchors pinning membrane nodes along one short edge (the pedicle)
  to the nodule: they carry the traction into the membrane and are what resection severs.
- **Grasp.** The left grasper holds the nodule as the needle is held: both jaws in contact and
  closing create a force-limited fixed constraint, released when the jaws open.
- **Cutting.** The right instrument is a pair of scissors (``assets/rm65_scissors.urdf``). A
  *closure* is the measured blade angle falling below ``CUT_ANGLE`` after having been above
  ``OPEN_ANGLE``; at a closure every remaining connection whose membrane node lies between the
  blades (in the blades' frame: along them within the blade length + 1 mm, across their width
  within ``cut_width``, between their planes within ``cut_gap``) is severed (its anchor
  removed). Bullet cannot cut a soft-body mesh at run time (bullet3#1824), so severing the
  anchors is the cut; the membrane relaxes back where it was severed.
- **Tearing.** Too much traction tears a connection (damage): a connection tears when a
  membrane spring at its node stretches beyond ``tear_strain`` x its rest length. Tears
  sever it too, but are counted as damage and a resection with a tear fails.
- **Boundary drift** (a disturbance): under traction the nodule slides in the grasp toward
  its pedicle at ``boundary_drift`` x strain [m/s], so the cutting boundary moves during
  execution beyond what the tent alone does (at most ``MAX_DRIFT`` in all).
"""
from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from tdhd_rl.envs.geometry import quat_conj, quat_rotate
from tdhd_rl.envs.platform import ARMS, SceneConfig
from tdhd_rl.envs.scene import ASSET, SIM_SCALE, PlatformScene, world_read

__all__ = ["CUT_ANGLE", "OPEN_ANGLE", "SCISSORS", "TissueConfig", "TissueProperties", "TissueScene"]

SCISSORS = ASSET.with_name("rm65_scissors.urdf")
CUT_ANGLE = 0.08  #: [rad] blade angle below which a closure cuts
OPEN_ANGLE = 0.3  #: [rad] the blades must have opened beyond this since the last closure
MAX_DRIFT = 0.006  #: [m] the held nodule slides at most this far in the jaws
BLADE_LENGTH = 0.012  #: [m] (the URDF's blade boxes); the scissors' TCP is at their midpoint
MEMBRANE_COLOR = (0.93, 0.62, 0.60, 1.0)  #: the pad's colour
LESION_COLOR = (0.84, 0.50, 0.50, 1.0)  #: a slightly darker, redder pink: limited contrast


@dataclass
class TissueProperties:
    """Mechanical properties of the phantom and the lesion's connections (the env randomizes
    ``stiffness`` per trial within ``stiffness_range`` when that is set)."""

    stiffness: float = 30.0  #: membrane spring stiffness (PyBullet mass-spring, sim units)
    damping: float = 0.1  #: membrane spring damping
    bending: float = 4.0  #: bending-spring stiffness
    #: [kg]; with the stiffness it sets the springs' frequency: Bullet's mass-spring solver
    #: explodes at 240 Hz once sqrt(k / node mass) / 240 nears 1 (measured: 0.02 kg over 289
    #: nodes at k = 60 blows up in 8 steps)
    membrane_mass: float = 0.05
    tear_strain: float = 3.0  #: a connection tears when a spring at its node exceeds this x rest length
    connections: int = 3  #: pedicle nodes pinned to the lesion
    cut_width: float = 0.0035  #: [m] half-width (along the blades' width) of the region a closure cuts
    cut_gap: float = 0.003  #: [m] half-distance between the blade planes within which a node is cut


@dataclass
class TissueConfig(SceneConfig):
    """Scene settings of the tissue suite: the platform's plus the membrane and the lesion.

    Physics: 240 Hz (the membrane's springs need it, see ``TissueProperties.membrane_mass``) and
    10 solver iterations: every tissue expert keeps its success rate (docs/envs.md, "Physics")."""

    solver_iterations: int = 10

    membrane_size: float = 0.030  #: side of the square membrane [m]
    #: nodes per side (5 mm spacing): the soft body's cost grows fast with its node count
    #: (measured 76 / 44 / 28 control steps/s for 7 / 9 / 11 nodes per side on 2 busy cores)
    membrane_nodes: int = 7
    lesion_size: tuple[float, float, float] = (0.004, 0.007, 0.004)  #: across, along, height [m]
    lesion_mass: float = 0.002  #: [kg]
    tissue: TissueProperties = field(default_factory=TissueProperties)

    @property
    def spacing(self) -> float:
        return self.membrane_size / (self.membrane_nodes - 1)


class TissueScene(PlatformScene):
    """The platform with the deformable phantom, the lesion, grasper (left) and scissors
    (right). Same control, cameras and safety layer as every :class:`PlatformScene`."""

    instruments = {"left": ASSET, "right": SCISSORS}
    #: disturbance: slide speed of the held nodule toward its pedicle per unit of excess strain
    #: [m/s]; the env sets it for the evaluated stage only (not while an expert sets it up)
    boundary_drift = 0.0
    grasp_force = 200.0  #: force limit of the grasp constraint (sim units)

    def __init__(self, config: TissueConfig | None = None):
        self._mesh_dir = tempfile.mkdtemp(prefix="tdhd_tissue_")
        self._layout = None  # (membrane centre xy, yaw, lesion pedicle node indices) of the next build
        super().__init__(config or TissueConfig())

    # -- construction ---------------------------------------------------------------------------
    def _build_world(self) -> None:
        c, cfg = self.client, self.cfg
        c.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD)
        c.setTimeStep(1.0 / cfg.physics_hz)
        c.setGravity(0, 0, -9.81 * SIM_SCALE)
        c.setPhysicsEngineParameter(numSolverIterations=cfg.solver_iterations, deterministicOverlappingPairs=1)

    _phantom_xy = np.zeros(2)

    def _build_phantom(self) -> None:
        super()._build_phantom()
        S, sz = SIM_SCALE, self.cfg.phantom_size[2]
        self.client.resetBasePositionAndOrientation(
            self.phantom, [S * self._phantom_xy[0], S * self._phantom_xy[1], S * sz / 2], [0, 0, 0, 1]
        )

    def _build_objects(self) -> None:
        centre, yaw = self._layout or (np.zeros(2), 0.0)
        self._membrane_frame = (np.asarray(centre, dtype=float), float(yaw))
        self.membrane = self._build_membrane(centre, yaw)
        self.lesion = self._build_lesion()
        self.graspable = self.lesion
        self.connections: list[dict] = []
        self.cuts, self.tears = 0, 0
        self.scissors_armed = True

    def _grid(self, centre, yaw) -> np.ndarray:
        """``[n * n, 3]`` rest positions of the membrane nodes (world, true scale), row-major in
        the membrane frame (x along a row)."""
        cfg = self.cfg
        n, half = cfg.membrane_nodes, cfg.membrane_size / 2
        u = np.linspace(-half, half, n)
        local = np.array([(x, y) for y in u for x in u])
        c, s = math.cos(yaw), math.sin(yaw)
        xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(centre)
        z = np.full((len(xy), 1), cfg.surface_z + 0.0006)
        return np.concatenate([xy, z], axis=1)

    def _build_membrane(self, centre, yaw) -> int:
        c, cfg, tp = self.client, self.cfg, self.cfg.tissue
        n = cfg.membrane_nodes
        self._rest = self._grid(centre, yaw)
        # a fresh file name per build: PyBullet caches meshes by file name
        self._builds = getattr(self, "_builds", 0) + 1
        path = os.path.join(self._mesh_dir, f"membrane_{self._builds}.obj")
        with open(path, "w") as f:
            for v in self._rest * SIM_SCALE:
                f.write(f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}\n")
            for j in range(n - 1):
                for i in range(n - 1):
                    a = j * n + i + 1
                    f.write(f"f {a} {a + 1} {a + n + 1}\nf {a} {a + n + 1} {a + n}\n")
        body = c.loadSoftBody(
            path, basePosition=[0, 0, 0], scale=1.0, mass=tp.membrane_mass, useNeoHookean=0, useMassSpring=1,
            useBendingSprings=1, springElasticStiffness=tp.stiffness, springDampingStiffness=tp.damping,
            springBendingStiffness=tp.bending, useSelfCollision=0, frictionCoeff=0.5, useFaceContact=1,
            collisionMargin=0.0005 * SIM_SCALE,
        )
        os.unlink(path)
        c.changeVisualShape(body, -1, rgbaColor=list(MEMBRANE_COLOR), flags=p.VISUAL_SHAPE_DOUBLE_SIDED)
        for j in range(n):
            for i in range(n):
                if i in (0, n - 1) or j in (0, n - 1):
                    c.createSoftBodyAnchor(body, j * n + i, self.phantom, -1)
        # grid neighbours of every node (structural springs), for the strain at a connection
        self._neighbours = {}
        for j in range(n):
            for i in range(n):
                self._neighbours[j * n + i] = [
                    jj * n + ii for ii, jj in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)) if 0 <= ii < n and 0 <= jj < n
                ]
        return body

    def _build_lesion(self) -> int:
        c, cfg, S = self.client, self.cfg, SIM_SCALE
        half = np.array(cfg.lesion_size) / 2 * S
        col = c.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist())
        vis = c.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=list(LESION_COLOR))
        body = c.createMultiBody(cfg.lesion_mass, col, vis, basePosition=[0, 0, 1])
        c.changeDynamics(body, -1, lateralFriction=1.0)
        return body

    # -- episode ----------------------------------------------------------------------------------
    def reset_tissue(self, *, lesion_xy: np.ndarray, lesion_yaw: float, phantom_xy: np.ndarray,
                     tissue: TissueProperties | None = None) -> None:
        """Rebuild the world with the membrane around the lesion, the lesion's pedicle on a
        membrane row (its connection nodes along it), arms home."""
        cfg = self.cfg
        if tissue is not None:
            cfg.tissue = tissue
        spacing = cfg.spacing
        # the pedicle (the lesion's -y edge in its frame) sits on a node of the membrane's
        # central row, so the connection nodes lie along it
        c, s = math.cos(lesion_yaw), math.sin(lesion_yaw)
        along = np.array([-s, c])  # lesion +y
        pedicle = np.asarray(lesion_xy) - along * (cfg.lesion_size[1] / 2)
        # membrane frame: centred on the pedicle, rows along the lesion's x
        self._layout = (pedicle, float(lesion_yaw))
        self._phantom_xy = np.asarray(phantom_xy, dtype=float)  # the pad is placed before the membrane anchors to it
        super().reset(phantom_xy=phantom_xy)
        self._place_lesion(lesion_xy, lesion_yaw)
        self._connect()

    def _place_lesion(self, xy, yaw) -> None:
        c, cfg, S = self.client, self.cfg, SIM_SCALE
        z = cfg.surface_z + 0.0012 + cfg.lesion_size[2] / 2
        quat = c.getQuaternionFromEuler([0, 0, yaw])
        c.resetBasePositionAndOrientation(self.lesion, [S * xy[0], S * xy[1], S * z], quat)
        c.resetBaseVelocity(self.lesion, [0, 0, 0], [0, 0, 0])

    def _connect(self) -> None:
        """Pin ``connections`` membrane nodes of the pedicle row, centre first, to the lesion."""
        c, k, n = self.client, self.cfg.tissue.connections, self.cfg.membrane_nodes
        centre = (n // 2) * n + n // 2
        offsets = [0] + [s * d for d in range(1, n // 2) for s in (-1, 1)]
        nodes = [centre + o for o in offsets[:k]]
        self.connections = []
        for node in sorted(nodes):
            anchor = c.createSoftBodyAnchor(self.membrane, node, self.lesion, -1)
            self.connections.append({"node": node, "anchor": anchor})

    # -- state ------------------------------------------------------------------------------------
    @world_read
    def membrane_nodes(self) -> np.ndarray:
        """``[n * n, 3]`` current node positions [m]."""
        data = self.client.getMeshData(self.membrane, -1, flags=p.MESH_DATA_SIMULATION_MESH)
        return np.asarray(data[1], dtype=float) / SIM_SCALE

    @world_read
    def lesion_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self.client.getBasePositionAndOrientation(self.lesion)
        return np.array(pos) / SIM_SCALE, np.array(quat)

    @world_read
    def lesion_point(self) -> np.ndarray:
        """The abnormal point: the top centre of the nodule."""
        pos, quat = self.lesion_pose()
        return pos + quat_rotate(quat, [0.0, 0.0, self.cfg.lesion_size[2] / 2])

    def pedicle_points(self) -> np.ndarray:
        """``[k, 3]`` current positions of the remaining connections' membrane nodes."""
        if not self.connections:
            return np.zeros((0, 3))
        nodes = self.membrane_nodes()
        return nodes[[cn["node"] for cn in self.connections]]

    def connection_strain(self, nodes: np.ndarray | None = None) -> float:
        """Largest stretch ratio (length / rest length) of a membrane spring at a remaining connection."""
        if not self.connections:
            return 1.0
        nodes = self.membrane_nodes() if nodes is None else nodes
        worst = 1.0
        for cn in self.connections:
            i = cn["node"]
            for j in self._neighbours[i]:
                rest = np.linalg.norm(self._rest[i] - self._rest[j])
                worst = max(worst, float(np.linalg.norm(nodes[i] - nodes[j]) / rest))
        return worst

    @property
    def rest_nodes(self) -> np.ndarray:
        """``[n * n, 3]`` rest positions of the membrane nodes [m] (as built)."""
        return self._rest

    def membrane_deformation(self) -> float:
        """Largest node displacement from its rest position [m] (how much the phantom deforms)."""
        return float(np.linalg.norm(self.membrane_nodes() - self._rest, axis=1).max())

    # -- grasp and cut ------------------------------------------------------------------------------
    def _build_arms(self) -> None:
        super()._build_arms()
        c = self.client
        # the scissors' blades pass through the nodule's connections, not into the nodule; the
        # jaws and blades pinch into the membrane (as into the pad) instead of shoving it
        for jaw in self.arms["right"]["jaws"]:
            c.setCollisionFilterPair(self.arms["right"]["body"], self.lesion, jaw, -1, 0)
        for side in ARMS:
            for jaw in self.arms[side]["jaws"]:
                c.setCollisionFilterPair(self.arms[side]["body"], self.membrane, jaw, -1, 0)
        # The membrane touches only the pad it lies on and the nodule it holds. Bullet tests every
        # node against every rigid body whose bounding box overlaps the membrane's (a soft-rigid
        # pair costs as much as the membrane's own solve), so the pairs that cannot touch are
        # filtered: the table below the pad, and the instruments' links above their jaws (the
        # wrists stay >= 5 mm above the jaw tips, which is as deep as the jaws pinch into it)
        c.setCollisionFilterPair(self.membrane, self.table, -1, -1, 0)
        for side in ARMS:
            arm = self.arms[side]
            for link in range(-1, c.getNumJoints(arm["body"])):
                if link not in arm["jaws"]:
                    c.setCollisionFilterPair(arm["body"], self.membrane, link, -1, 0)

    def _update_objects(self) -> None:
        # only the left grasper holds the lesion; the right instrument is the scissors
        self._update_grasp("left")
        self._update_cut()
        self._update_tears()

    def _update_grasp(self, side: str) -> None:
        c, arm = self.client, self.arms[side]
        closing = self.targets[side]["jaw"] < 0.2
        g = self.grasps[side]
        if g is not None:
            if not closing:
                self.release(side)
                return
            g["steps"] += 1
            if self.boundary_drift:
                self._drift(side)
            return
        if not closing or not all(self.jaw_contacts(side)):
            return
        tcp_pos, tcp_quat = self.tcp_pose(side)
        l_pos, l_quat = c.getBasePositionAndOrientation(self.lesion)
        rel_pos, rel_quat = c.multiplyTransforms(
            *c.invertTransform((tcp_pos * SIM_SCALE).tolist(), tcp_quat.tolist()), l_pos, l_quat
        )
        cid = c.createConstraint(
            arm["body"], arm["tcp"], self.lesion, -1, p.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=rel_pos, childFramePosition=[0, 0, 0], parentFrameOrientation=rel_quat,
        )
        c.changeConstraint(cid, maxForce=self.grasp_force)
        for jaw in arm["jaws"]:
            c.setCollisionFilterPair(arm["body"], self.lesion, jaw, -1, 0)
        self.grasps[side] = {"cid": cid, "rel_pos": np.array(rel_pos), "rel_quat": np.array(rel_quat), "steps": 0}

    def grasp_steps(self, side: str) -> int:
        """Control steps the current grasp of ``side`` has held (0 when none)."""
        g = self.grasps[side]
        return 0 if g is None else int(g["steps"])

    def _drift(self, side: str) -> None:
        """Slide the held nodule toward its pedicle in proportion to the traction strain: the
        nodule is moved (its pinned membrane nodes follow) and the grasp constraint's pivot on
        it shifts by the same amount along its long axis, so the jaws hold it ``drift`` nearer
        its pedicle with the rest of the grasp unchanged."""
        c, g = self.client, self.grasps[side]
        excess = self.connection_strain() - 1.0
        if excess <= 0 or not self.connections:
            return
        step = min(self.boundary_drift * excess / self.cfg.control_hz, MAX_DRIFT - g.get("drift", 0.0))
        if step <= 0:
            return
        g["drift"] = g.get("drift", 0.0) + step
        l_pos, l_quat = c.getBasePositionAndOrientation(self.lesion)
        toward = quat_rotate(np.array(l_quat), [0.0, -1.0, 0.0])  # lesion -y: its pedicle
        velocity = c.getBaseVelocity(self.lesion)
        c.resetBasePositionAndOrientation(self.lesion, (np.array(l_pos) + toward * step * SIM_SCALE).tolist(), l_quat)
        c.resetBaseVelocity(self.lesion, *velocity)
        # the nodule's point at +drift along its long axis now sits where its origin sat in the
        # jaws; the grasp keeps the pose it was taken at (re-anchoring it at the current, sagging
        # pose every step would ratchet the nodule down out of the lift)
        c.changeConstraint(g["cid"], jointChildPivot=[0.0, g["drift"] * SIM_SCALE, 0.0], maxForce=self.grasp_force)

    def blade_angle(self) -> float:
        return float(self.jaw_angles("right").mean())

    def between_blades(self, points: np.ndarray) -> np.ndarray:
        """Which of ``points [k, 3]`` lie in the region a closure of the scissors cuts."""
        tp = self.cfg.tissue
        tcp, quat = self.tcp_pose("right")
        local = np.array([quat_rotate(quat_conj(quat), q - tcp) for q in points]).reshape(-1, 3)
        return (
            (np.abs(local[:, 0]) <= tp.cut_gap)
            & (np.abs(local[:, 1]) <= tp.cut_width)
            & (np.abs(local[:, 2]) <= BLADE_LENGTH / 2 + 0.001)
        )

    def _update_cut(self) -> None:
        angle = self.blade_angle()
        if angle > OPEN_ANGLE:
            self.scissors_armed = True
            return
        if not (self.scissors_armed and angle < CUT_ANGLE):
            return
        self.scissors_armed = False  # one closure, one cut
        if not self.connections:
            return
        inside = self.between_blades(self.pedicle_points())
        for cn, cut in zip(list(self.connections), inside):
            if cut:
                self._sever(cn)
                self.cuts += 1

    def _update_tears(self) -> None:
        if not self.connections:
            return
        tp = self.cfg.tissue
        nodes = self.membrane_nodes()
        for cn in list(self.connections):
            i = cn["node"]
            for j in self._neighbours[i]:
                rest = np.linalg.norm(self._rest[i] - self._rest[j])
                if np.linalg.norm(nodes[i] - nodes[j]) > tp.tear_strain * rest:
                    self._sever(cn)
                    self.tears += 1
                    break

    def _sever(self, connection: dict) -> None:
        self.client.removeConstraint(connection["anchor"])
        self.connections.remove(connection)

    def close(self) -> None:
        super().close()
        import shutil

        shutil.rmtree(self._mesh_dir, ignore_errors=True)
