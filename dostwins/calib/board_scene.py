"""The printed board in a twin scene: board pictures "from a real cell" whose cameras and robot poses are known.

A :class:`BoardScene` is a :class:`~dostwins.scene.build.Scene` with the board's image as a textured plate: lying
in the world where it is put (``place_board``), or carried by the robot's first arm at a fixed pose in its tool
centre point's frame (eye-to-hand pictures). The plate is the board image printed with a white margin, exactly the
board's size; its body frame is the board frame of :mod:`dostwins.calib.board` (origin at the squares' top-left
corner, z into the board).

The samplers draw where the board is in a camera's view (:func:`sample_board_in_view`) and turn that into a board
pose in the world (a fixed scene camera, board in the world), a joint configuration (a fixed scene camera, board in
the gripper) or a joint configuration that puts a wrist camera there (board in the world), solved with the robot's
IK. Tests and ``bench/calibrate_camera.py`` calibrate from these pictures and compare with the scene's own cameras.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize

from ..robots.ik import RobotIK
from ..robots.spec import ROBOT_PREFIX, RobotSpec
from ..scene.build import Scene
from ..scene.cameras import intrinsics_matrix
from ..scene.spec import RobotCameraSpec, SceneCamera, SceneSpec
from .board import DEFAULT_BOARD, BoardSpec, board_image, parse_board
from ..geometry import rotation_angle
from .transforms import CV_TO_MJ, from_pos_quat, from_rvec, invert, pose, to_pos_quat

BOARD_BODY = "calib/board"
BOARD_OF_CELL = parse_board(DEFAULT_BOARD)  # the board rendered_cell shows
# the board carried by the gripper: 6 cm beyond the tool centre point, its printed face looking along the tool's
# z axis (away from the hand), its x along the tool's y
TCP_BOARD = pose(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]), [0.0, 0.0, 0.06])


class BoardScene(Scene):
    """A scene with the board in it (``carried``: by the first arm, at ``tcp_board`` in its TCP frame; else lying
    in the world on a mocap body, moved by :meth:`place_board`). ``px_per_square``: the texture's resolution."""

    def __init__(self, spec: SceneSpec, board: BoardSpec, carried: bool = False,
                 tcp_board: np.ndarray = TCP_BOARD, px_per_square: int = 64, robot: str | None = None):
        self.board = board
        self.carried = carried
        self.tcp_board = np.asarray(tcp_board, dtype=np.float64)
        self.px_per_square = px_per_square
        super().__init__(spec, robot=robot)
        self.board_body = self.model.body(BOARD_BODY).id

    def _mjspec(self) -> mujoco.MjSpec:
        mj = super()._mjspec()
        if self.carried:
            arm = self.robot.arms[0]
            site = mj.site(ROBOT_PREFIX + arm.ee_site)
            T_body_board = from_pos_quat(site.pos, site.quat) @ self.tcp_board
            parent = site.parent
        else:
            T_body_board, parent = np.eye(4), mj.worldbody
        pos, quat = to_pos_quat(T_body_board)
        body = parent.add_body(name=BOARD_BODY, pos=pos, quat=quat, mocap=not self.carried)
        add_board_plate(mj, body, self.board, self.px_per_square)
        return mj

    def place_board(self, data: mujoco.MjData, T_world_board: np.ndarray) -> None:
        """Put the (world) board at a pose; call ``mj_forward`` after."""
        if self.carried:
            raise ValueError("the board is carried by the gripper: move the arm instead")
        pos, quat = to_pos_quat(T_world_board)
        mocap = self.model.body_mocapid[self.board_body]
        data.mocap_pos[mocap], data.mocap_quat[mocap] = pos, quat

    def board_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The board frame in the world (after ``mj_forward``)."""
        return pose(data.xmat[self.board_body].reshape(3, 3), data.xpos[self.board_body])


def add_board_plate(mj: mujoco.MjSpec, body: mujoco.MjsBody, board: BoardSpec, px_per_square: int) -> None:
    """A flat textured mesh in ``body``'s frame: the board image with its margin, the squares' top-left corner at
    the body's origin, the printed face looking along the body's -z. Seen by cameras, touched by nothing."""
    margin_px = px_per_square // 4
    image = board_image(board, px_per_square, margin_px)
    h, w = image.shape
    tex = mj.add_texture(name=f"{BOARD_BODY}/tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=w, height=h,
                         nchannel=3)
    tex.data = np.repeat(image[:, :, None], 3, axis=2).tobytes()
    mat = mj.add_material(name=f"{BOARD_BODY}/mat", specular=0.0, shininess=0.0, reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{BOARD_BODY}/tex"
    m = margin_px / px_per_square * board.square
    bw, bh = board.extent
    x0, y0, x1, y1 = -m, -m, bw + m, bh + m
    # texture (u, v) = (0, 0) is the image's first row; faces wound so that their normal is -z (the printed face)
    mesh = mj.add_mesh(name=f"{BOARD_BODY}/plate", uservert=[x0, y0, 0, x1, y0, 0, x1, y1, 0, x0, y1, 0],
                       userface=[0, 2, 1, 0, 3, 2], usertexcoord=[0, 0, 1, 0, 1, 1, 0, 1])
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    body.add_geom(name=f"{BOARD_BODY}/plate", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{BOARD_BODY}/plate",
                  material=f"{BOARD_BODY}/mat", rgba=[1, 1, 1, 1], contype=0, conaffinity=0, mass=0.05)


# ------------------------------------------------------------------------------------------------ the true cameras
@dataclass(frozen=True)
class TrueCamera:
    """A camera as the simulator has it: size, OpenCV intrinsics (pixel centres at integers) and its pose."""

    size: ImageSize
    K: np.ndarray  # 3x3, OpenCV's convention
    T_world_cam: np.ndarray  # OpenCV camera axes
    T_world_mjcam: np.ndarray  # the same pose with MuJoCo's camera axes (as the simulator has it)


def true_camera(scene: Scene, data: mujoco.MjData, camera: str) -> TrueCamera:
    """The camera ``camera`` (a model camera name) of a scene in its current state (after ``mj_forward``)."""
    m = scene.model
    c = m.camera(camera).id
    size = scene.cameras[camera]
    K = intrinsics_matrix(m, c, size.width, size.height)
    K[:2, 2] -= 0.5  # dostwins counts pixels from their corner, OpenCV from the first pixel's centre
    mj = pose(data.cam_xmat[c].reshape(3, 3), data.cam_xpos[c])
    return TrueCamera(size, K, pose(mj[:3, :3] @ CV_TO_MJ, mj[:3, 3]), mj)


def offset_camera(cam: SceneCamera, rng: np.random.Generator, pos_std: float = 0.02, rot_std: float = 0.02,
                  focal_std: float = 0.05, centre_std: float = 0.02) -> SceneCamera:
    """The camera a lab actually has where the scene says ``cam``: intrinsics (fx != fy, principal point off the
    centre) and pose drawn around the nominal ones, from ``rng``."""
    from ..scene.cameras import camera_pose

    size = cam.image_size
    if cam.intrinsics is not None:
        fx, fy, cx, cy = cam.intrinsics
    else:
        fy = size.height / (2 * np.tan(np.radians(cam.fovy) / 2))
        fx, cx, cy = fy, size.width / 2, size.height / 2
    scale = 1 + rng.normal(0, focal_std, 2)
    intrinsics = [fx * scale[0], fy * scale[1], cx + rng.normal(0, centre_std) * size.width,
                  cy + rng.normal(0, centre_std) * size.height]
    pos, quat = camera_pose(cam)
    T = from_pos_quat(pos, quat)
    T = T @ from_rvec(rng.normal(0, rot_std, 3), rng.normal(0, pos_std, 3))
    pos, quat = to_pos_quat(T)
    return replace(cam, intrinsics=[float(v) for v in intrinsics], fovy=None, pos=pos.tolist(), quat=quat.tolist(),
                   lookat=None, calibration=None)


def offset_robot_camera(robot: RobotSpec, view: str, size: ImageSize, rng: np.random.Generator,
                        **offsets: float) -> RobotCameraSpec:
    """A robot camera's ``[robot.cameras.<view>]`` calibration as a lab's camera differs from the model's: see
    :func:`offset_camera` (the pose in the mount body's frame)."""
    from .mounts import robot_camera_body

    name = robot.wrist_cameras.get(view, view)
    mount = next((c for c in robot.cameras if c.name == name), None)
    if mount is not None:
        pos, quat, fovy = list(mount.pos), list(mount.quat), mount.fovy
    else:
        c = robot.build().camera(name)
        if c is None or robot_camera_body(robot, view) is None:
            raise KeyError(f"{robot.name} carries no camera {view!r}")
        model = robot.build().compile()  # the model's own camera (any way of orienting it): its compiled pose
        i = model.camera(name).id
        pos, quat, fovy = model.cam_pos[i].tolist(), model.cam_quat[i].tolist(), float(model.cam_fovy[i])
    cam = offset_camera(SceneCamera(name=name, size=size.to_wh(), fovy=fovy, pos=pos, quat=quat, body="<robot>"),
                        rng, **offsets)
    return RobotCameraSpec(size=cam.size, intrinsics=cam.intrinsics, pos=cam.pos, quat=cam.quat)


# ------------------------------------------------------------------------------------------------ views
def fill_depths(board: BoardSpec, cam: TrueCamera, span: tuple[float, float] = (0.45, 0.8)) -> tuple[float, float]:
    """The depths (metres) at which the board, facing the camera, spans ``span`` of the image (width or height,
    whichever it fills first)."""
    bw, bh = board.extent
    w, h = cam.size.width, cam.size.height
    # the depth at which the board fills the image exactly, by width and by height: the nearer one bounds
    full = min(cam.K[0, 0] * bw / w, cam.K[1, 1] * bh / h)
    return full / span[1], full / span[0]


def sample_board_in_view(board: BoardSpec, cam: TrueCamera, rng: np.random.Generator,
                         depth: tuple[float, float] | None = None, tilt: float = np.radians(40), fill: float = 0.9,
                         free: np.ndarray | None = None, tries: int = 400) -> np.ndarray:
    """A board pose in the camera's (OpenCV) frame: centre at a depth in ``depth`` (metres; default
    :func:`fill_depths`), facing the camera within ``tilt`` radians, turned about its normal at random, every corner
    inside the middle ``fill`` of the image and on a ``free`` pixel ((H, W) bool: where nothing of the robot is
    always in the way; default all)."""
    w, h = cam.size.width, cam.size.height
    bw, bh = board.extent
    depth = fill_depths(board, cam) if depth is None else depth
    allowed = view_mask(cam, fill, free)
    centres = np.argwhere(allowed)
    if not len(centres):
        raise RuntimeError(f"no free pixel in the {w}x{h} view")
    centre = np.array([bw / 2, bh / 2, 0.0])
    for _ in range(tries):
        axis = rng.normal(size=3)
        axis[2] = 0.0
        axis /= np.linalg.norm(axis)
        R = from_rvec(axis * rng.uniform(0, tilt), np.zeros(3))[:3, :3] @ \
            from_rvec(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]), np.zeros(3))[:3, :3]
        d = rng.uniform(*depth)
        v, u = centres[rng.integers(len(centres))] + rng.uniform(0, 1, 2)
        ray = np.linalg.solve(cam.K, [u, v, 1.0])
        t = ray / ray[2] * d - R @ centre
        if in_view(board, cam, pose(R, t), allowed):
            return pose(R, t)
    raise RuntimeError(f"no board pose at depth {depth} fits the {w}x{h} view in {tries} tries")


def view_mask(cam: TrueCamera, fill: float = 0.9, free: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: the middle ``fill`` of the image, where ``free``."""
    w, h = cam.size.width, cam.size.height
    lo, hi = (1 - fill) / 2, (1 + fill) / 2
    allowed = np.zeros((h, w), dtype=bool)
    allowed[int(lo * h): int(np.ceil(hi * h)), int(lo * w): int(np.ceil(hi * w))] = True
    return allowed if free is None else allowed & free


def in_view(board: BoardSpec, cam: TrueCamera, T_cam_board: np.ndarray, allowed: np.ndarray) -> bool:
    """Whether every corner of the board at ``T_cam_board`` is in front of the camera on an ``allowed`` pixel."""
    p = board.corners @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    if (p[:, 2] <= 0.05).any():
        return False
    px = p @ cam.K.T
    px = np.round(px[:, :2] / px[:, 2:]).astype(int)
    h, w = allowed.shape
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    return bool(inside.all() and allowed[px[:, 1], px[:, 0]].all())


def free_pixels(scene: Scene, data: mujoco.MjData, camera: str, body: int, grow: int = 3) -> np.ndarray:
    """(H, W) bool: pixels of a robot camera where nothing that moves with its mount ``body`` (the hand, the
    fingers) is seen, ``grow`` pixels away from it."""
    import cv2

    from ..render.mesh import MeshRenderer

    m = scene.model
    carried = {body}
    for b in range(m.nbody):  # the body and everything below it: the fingers move with the hand
        if m.body_parentid[b] in carried:
            carried.add(b)
    seg = MeshRenderer(m, {camera: scene.cameras[camera]}).segmentation(data, camera)
    ids = np.flatnonzero(np.isin(m.geom_bodyid, sorted(carried)))
    blocked = np.isin(seg, ids).astype(np.uint8)
    blocked = cv2.dilate(blocked, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    return blocked == 0


def reach(scene: Scene, ik: RobotIK, T_world_tcp: np.ndarray, tol: tuple[float, float] = (0.01, np.radians(3))
          ) -> np.ndarray | None:
    """Arm joint positions that put the first arm's tool centre point near a world pose (within ``tol``: metres,
    radians), or None if that is out of reach. Targets still far off after a few steps are given up early."""
    T_want = invert(from_pos_quat(scene.base_pos, scene.base_quat)) @ T_world_tcp
    pos, quat = to_pos_quat(T_want)
    q = ik.arm_q(ik.q_home)
    for iterations, give_up in ((40, (0.05, np.radians(15))), (200, tol)):
        q = ik.solve(q, [(pos, quat)], iterations=iterations)
        err = invert(T_want) @ from_pos_quat(*ik.forward(q)[0])
        if np.linalg.norm(err[:3, 3]) > give_up[0] or rotation_angle(err[:3, :3]) > give_up[1]:
            return None
    return q


# ------------------------------------------------------------------------------------------------ pictures
@dataclass
class Pictures:
    """Rendered board pictures: the files, and per picture the arm's joint positions (None: the board was moved
    in the world, the arm stayed home) and the board's true pose in the world."""

    paths: list
    joints: list
    T_world_board: list


def _above_table(scene: Scene, T_world_board: np.ndarray, board: BoardSpec, clearance: float = 0.02) -> bool:
    corners = board.corners @ T_world_board[:3, :3].T + T_world_board[:3, 3]
    return bool((corners[:, 2] > scene.spec.table.height + clearance).all())


def render_pictures(scene: BoardScene, camera: str, n: int, rng: np.random.Generator, folder: str | Path, *,
                    depth: tuple[float, float] | None = None, tilt: float = np.radians(40),
                    T_world_board: np.ndarray | None = None, max_tries: int = 40) -> Pictures:
    """``n`` pictures of the board from ``camera`` (a model camera name) written as PNGs under ``folder``:

    - a scene camera and a board in the world: the board is moved (the arm stays home);
    - a scene camera and a carried board: the arm puts the board in view (IK);
    - a robot camera (``robot/...``) and the board lying in the world at ``T_world_board``: the arm puts the
      camera above it (IK).
    """

    from PIL import Image

    from ..render.mesh import MeshRenderer

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    m = scene.model
    d = mujoco.MjData(m)
    scene.reset(d, np.random.default_rng(0))
    mounted = camera.startswith(ROBOT_PREFIX)
    if mounted:
        if scene.carried or T_world_board is None:
            raise ValueError("a robot camera looks at a board lying in the world: give T_world_board")
        scene.place_board(d, T_world_board)
    mujoco.mj_forward(m, d)
    cam = true_camera(scene, d, camera)
    ik = RobotIK(scene.robot) if (scene.carried or mounted) else None
    T_tcp_cam = None
    if mounted:
        arm = scene.binding.arms[0]
        T_world_tcp = pose(d.site_xmat[arm.site].reshape(3, 3), d.site_xpos[arm.site])
        T_tcp_cam = invert(T_world_tcp) @ cam.T_world_cam
    renderer = MeshRenderer(m, {camera: cam.size})
    free = None
    if mounted:  # the hand hides part of the view: the board goes where it does not, at a size that fits there
        free = free_pixels(scene, d, camera, int(m.cam_bodyid[m.camera(camera).id]))
        if depth is None:
            rows = free.all(axis=1).mean() if free.all(axis=1).any() else free.mean()
            near, far = fill_depths(scene.board, cam)
            depth = (near / max(rows, 0.2), far / max(rows, 0.2))
    out = Pictures([], [], [])
    home = scene.binding.home
    for i in range(n):
        for _ in range(max_tries):
            T_cam_board = sample_board_in_view(scene.board, cam, rng, depth, tilt, free=free)
            q = None
            if mounted:
                assert ik is not None and T_tcp_cam is not None and T_world_board is not None
                q = reach(scene, ik, T_world_board @ invert(T_cam_board) @ invert(T_tcp_cam))
            else:
                T_board = cam.T_world_cam @ T_cam_board
                if not _above_table(scene, T_board, scene.board):
                    continue
                if scene.carried:
                    assert ik is not None
                    q = reach(scene, ik, T_board @ invert(scene.tcp_board))
                else:
                    scene.place_board(d, T_board)
            if (scene.carried or mounted) and q is None:
                continue
            scene.binding.set_home(d, q if q is not None else home)
            mujoco.mj_forward(m, d)
            cam = true_camera(scene, d, camera)
            if in_view(scene.board, cam, invert(cam.T_world_cam) @ scene.board_pose(d), view_mask(cam, free=free)):
                break
        else:
            raise RuntimeError(f"picture {i}: no pose in {max_tries} tries puts the board in {camera}'s view")
        path = folder / f"board_{i:03d}.png"
        Image.fromarray(renderer.rgb(d, camera)).save(path)
        out.paths.append(path)
        out.joints.append(None if q is None else np.asarray(q, dtype=np.float64))
        out.T_world_board.append(scene.board_pose(d))
    return out


def write_states_csv(path: str | Path, robot_joints: tuple[str, ...], pictures: Pictures) -> None:
    """The robot states file of ``pictures`` (image, one column per joint), as a lab's logger would write it."""

    lines = [",".join(("image", *robot_joints))]
    for p, q in zip(pictures.paths, pictures.joints, strict=True):
        lines.append(",".join([Path(p).name, *(f"{v:.17g}" for v in q)]))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


# ------------------------------------------------------------------------------------------------ a whole cell
SETUPS = ("fixed", "eye-to-hand", "eye-in-hand")  # board moved before a fixed camera | in the gripper | under the wrist


@dataclass
class RenderedCell:
    """Board pictures of one camera of a "real" cell, and what calibration should find from them."""

    setup: str
    pictures: Pictures
    states: Path | None  # the robot states CSV (eye-to-hand and eye-in-hand)
    camera: str  # the camera's name for ``--camera`` (the view name of a robot camera)
    intrinsics: list[float]  # [fx, fy, cx, cy], dostwins' convention
    pose: np.ndarray  # the camera (MuJoCo's axes) in the frame calibration writes: world, or the mount body's
    nominal: SceneSpec  # the cell as its scene file says (no objects, nothing randomized)
    T_world_board: np.ndarray | None = None  # the board lying in the world (eye-in-hand)

    def errors(self, fields: dict, T_frame: np.ndarray | None = None) -> dict[str, float]:
        """How far a calibration file's fields are from the truth: the largest relative error of fx, fy, cx, cy, and
        (where the file has a pose; ``T_frame`` maps the file's frame into the truth's, e.g. the robot base into
        the world) the position error in mm and the orientation error in degrees."""
        out = {"intrinsics_rel": float(np.max(np.abs(np.asarray(fields["intrinsics"]) / self.intrinsics - 1)))}
        if "pos" in fields:
            T = from_pos_quat(fields["pos"], fields["quat"])
            D = invert(self.pose) @ (T if T_frame is None else T_frame @ T)
            out["pos_mm"] = float(np.linalg.norm(D[:3, 3]) * 1000)
            out["rot_deg"] = float(np.degrees(rotation_angle(D[:3, :3])))
        return out


def nominal_cell(scene: SceneSpec, size: ImageSize, robot: str | None = None) -> SceneSpec:
    """A scene as a calibration cell: its first camera at ``size``, no objects (they would hide the board), nothing
    randomized."""
    cams = [replace(scene.cameras[0], size=size.to_wh())] if scene.cameras else []
    return replace(scene, robot=replace(scene.robot, name=robot or scene.robot.name), objects=[], cameras=cams,
                   randomize=replace(scene.randomize, camera_pos=0.0, camera_rot=0.0, light=0.0))


def rendered_cell(setup: str, scene: SceneSpec, folder: str | Path, n: int, seed: int, size: ImageSize,
                  robot: str | None = None, view: str = "wrist", px_per_square: int = 96) -> RenderedCell:
    """``n`` pictures of the board in ``scene``'s cell with its cameras offset from nominal (drawn from ``seed``):
    ``fixed`` and ``eye-to-hand`` by the scene's first camera, ``eye-in-hand`` by the robot's camera ``view``."""
    if setup not in SETUPS:
        raise ValueError(f"setup {setup!r}: expected one of {', '.join(SETUPS)}")
    folder = Path(folder)
    rng = np.random.default_rng(seed)
    nominal = nominal_cell(scene, size, robot)
    if setup == "eye-in-hand":
        from ..robots.registry import get_robot
        from .mounts import robot_camera_body

        rspec = get_robot(nominal.robot.name)
        rc = offset_robot_camera(rspec, view, size, rng)
        real = replace(nominal, robot=replace(nominal.robot, cameras={view: rc}))
        cell = BoardScene(real, BOARD_OF_CELL, px_per_square=px_per_square)
        x0, y0 = cell.base_pos[0] + 0.36, cell.base_pos[1] - BOARD_OF_CELL.extent[1] / 2
        T_board = pose(np.diag([1.0, -1.0, -1.0]), [x0, y0 + BOARD_OF_CELL.extent[1], nominal.table.height + 0.001])
        camera = cell.camera_name(view)
        pictures = render_pictures(cell, camera, n, rng, folder, T_world_board=T_board)
        states = folder / "states.csv"
        write_states_csv(states, rspec.arms[0].joints, pictures)
        assert rc.intrinsics is not None and robot_camera_body(rspec, view) is not None
        return RenderedCell(setup, pictures, states, view, list(rc.intrinsics), from_pos_quat(rc.pos, rc.quat),
                            nominal, T_board)
    cam_spec = offset_camera(nominal.cameras[0], rng)
    cell = BoardScene(replace(nominal, cameras=[cam_spec]), BOARD_OF_CELL, carried=setup == "eye-to-hand",
                      px_per_square=px_per_square)
    pictures = render_pictures(cell, cam_spec.name, n, rng, folder)
    states = None
    if setup == "eye-to-hand":
        states = folder / "states.csv"
        write_states_csv(states, cell.robot.arms[0].joints, pictures)
    d = mujoco.MjData(cell.model)
    cell.reset(d, np.random.default_rng(0))
    mujoco.mj_forward(cell.model, d)
    truth = true_camera(cell, d, cam_spec.name)
    assert cam_spec.intrinsics is not None
    return RenderedCell(setup, pictures, states, cam_spec.name, list(cam_spec.intrinsics), truth.T_world_mjcam, nominal)
