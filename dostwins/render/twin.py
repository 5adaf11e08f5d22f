"""A twin scene's cameras rendered as meshes, gaussian splats, or both composited by depth.

Each camera has a mode (the scene's ``cameras[].mode``, or one given for all):

- ``mesh``: MuJoCo's OpenGL renderer (``MeshRenderer``).
- ``splat``: gaussian splats only. Bodies the scene gives a scan for (``[[splats]]``) show the scan;
  every other visible body gets splats made from its meshes (``meshsplat``), so any scene renders.
- ``hybrid``: the scene's scans as splats, and the bodies without a scan drawn by the mesh renderer;
  the two are composited per pixel by depth, so an unscanned robot still occludes the scanned cell.

Depth is z depth in metres in every mode, and :data:`NO_DEPTH` (0) where nothing is seen (the mesh renderer's
far plane, and what the splat rasterizer leaves empty, both read as 0: "no data", as depth cameras write it).

Splats are stored in their body's frame and posed every frame from ``data.xpos``/``data.xquat``
(SH colour turns with the body). Splats made from meshes (``meshsplat.faithful_splats``) are opaque surfels
covering the triangles MuJoCo draws, cut along their creases, each geom as fine as the cameras rendering in
splat mode see it, and z-buffered by the rasterizer as OpenGL draws triangles; each frame and view the lighting
vertices of their triangles are lit with MuJoCo's lighting model (:mod:`dostwins.render.lighting`: headlight and
scene lights, ambient, diffuse, specular, spot cones) and interpolated across them (Gouraud), back faces culled;
the vertex colours follow the geoms' rgba, so a scene's colour randomization shows in splat mode too. In splat
mode they are composited by depth onto the backdrop MuJoCo draws for the scene's planes alone (the infinite
floor and the empty background), which splats cannot cover. The splat render of a scene is then its mesh render
(bench/splat_fidelity.py: 50 dB PSNR).

A scene's appearance calibration (:mod:`dostwins.scene.appearance`) maps each camera's rendered colours to the
real camera's (its light scales are in the compiled model already). A world camera with a ``background`` photo
(green screen, :mod:`dostwins.render.background`) then shows the photo wherever the mesh segmentation sees no
robot or object geom, in every mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexvla.data.imagesize import ImageSize, image_size

from ..assets import REPO_ASSETS
from ..scene.appearance import ColourTransform
from ..scene.cameras import intrinsics_matrix, opencv_rotation
from ..scene.spec import RENDER_MODES, SceneError
from .background import Background, scene_backgrounds
from .lighting import Gouraud, geom_materials, light_rows
from .mesh import MeshRenderer
from .splats import SH_C0, Splats, read_ply

if TYPE_CHECKING:
    from ..scene.build import Scene
    from .raster import SplatRasterizer, Views

DEFAULT_SPACING = 0.005  # metres between the splats made from meshes
DEFAULT_MAX_SPLATS = 150_000
SPLAT_OPACITY = 1.0  # opacity of the splats made from meshes (x the geom's alpha; opaque surfels below)
NO_DEPTH = 0.0  # the depth (metres) of a pixel where nothing is seen, in every render mode
DISK_STD = 0.5  # a uniform disk's standard deviation along an axis, in units of its semi-axis


@dataclass
class SceneSplats:
    """All splats of a scene in body frames as the rasterizer holds them (scans first), one body id per gaussian,
    and for the splats made from meshes their geom (-1 for scanned splats)."""
    splats: Splats
    body: np.ndarray
    geom: np.ndarray


def scan_splats(scene: Scene, nominal: mujoco.MjData | None = None) -> list[tuple[int, Splats]]:
    """The scene's ``[[splats]]`` as (body id, splats in the body's frame)."""
    from .binding import SplatBinding

    model = scene.model
    out = []
    for i, sp in enumerate(scene.spec.splats):
        where = f"{scene.spec.source}: splats[{i}]"
        body = 0 if sp.body == "world" else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, sp.body)
        if body < 0:
            raise SceneError(f"{where}.body: no body {sp.body!r} in the compiled scene")
        path = Path(sp.path) if Path(sp.path).is_absolute() else REPO_ASSETS / sp.path
        try:
            s = read_ply(path)
        except ValueError as e:
            raise SceneError(f"{where}.path: {e}") from None
        if sp.frame == "world" and body != 0:
            if nominal is None:
                nominal = scene.nominal_data()
            s = SplatBinding.from_world(model, nominal, s, np.full(len(s), body, np.int32)).local
        out.append((body, s))
    return out


@dataclass
class MadeSplats:
    """Splats made from meshes, in body frames: surfels (``meshsplat.faithful_splats``) whose colours are the
    surfaces' own (unlit), ``normals`` the body-frame surface normals at their centres, ``materials`` their geoms'
    (specular, shininess exponent, emission), ``texture`` their texture colour (white without one) and ``gouraud``
    the Gouraud shading of the triangles they lie on, which the rasterizer lights frame by frame; ``vertex_geom``
    the geom of each of its vertices."""
    splats: Splats
    body: np.ndarray
    geom: np.ndarray
    normals: np.ndarray
    materials: np.ndarray
    texture: np.ndarray
    gouraud: Gouraud
    vertex_geom: np.ndarray

    def __len__(self) -> int:
        return len(self.splats)

    def lit(self, scene: Scene, data: mujoco.MjData | None = None, camera: str | None = None) -> Splats:
        """The splats as gaussians for renderers without per-frame lighting: each disk as the gaussian of its
        spread (standard deviations :data:`DISK_STD` x its semi-axes), its colour the Gouraud colour of its triangle
        at its centre, shaded once by the scene's lights at the body poses of ``data`` (default the nominal pose)
        as ``camera`` sees them (the headlight and highlights follow the camera; default the model's first
        camera)."""
        model = scene.model
        data = scene.nominal_data() if data is None else data
        cam = 0 if camera is None else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if model.ncam and cam >= 0:
            eye, forward = data.cam_xpos[cam], -np.asarray(data.cam_xmat[cam]).reshape(3, 3)[:, 2]
        else:  # no camera: seen from straight above
            eye, forward = np.array([0.0, 0.0, 10.0]), np.array([0.0, 0.0, -1.0])
        out = self.splats.subset(np.arange(len(self.splats)))
        out.scales = (out.scales * DISK_STD).astype(np.float32)
        rows, ambient = light_rows(model, data)
        lit = self.gouraud.lit_vertices(data.xpos, data.xmat, rows, ambient, eye, forward)
        out.sh[:, 0] = (self.gouraud.at_centres(lit) * self.texture - 0.5) / SH_C0
        return out


def mesh_splats(scene: Scene, bodies: list[int], spacing: float = DEFAULT_SPACING,
                max_splats: int = DEFAULT_MAX_SPLATS, cameras: dict[str, ImageSize] | None = None,
                opacity: float = SPLAT_OPACITY, edge: float | None = None) -> MadeSplats:
    """Splats made from the visual geoms of ``bodies`` (planes left to the backdrop), in body frames, with their
    geoms, shading normals and materials: surfels on the triangles MuJoCo draws, each geom at the spacing that
    ``cameras`` (model camera name -> size; default every camera of the scene at its size) see about one pixel
    apart where it is nearest at the nominal pose (coarser where they are farther), at most ``spacing``, the pieces
    at most ``edge`` spacings long (default ``surfels.SURFEL_EDGE``; small ones for scan-like gaussians from
    :meth:`MadeSplats.lit`), all coarser together if that exceeds ``max_splats`` (``meshsplat.faithful_splats``)."""
    from .meshsplat import Eyes, faithful_splats, geom_spacings, splat_geoms

    model = scene.model
    cameras = dict(scene.cameras) if cameras is None else cameras
    geoms = splat_geoms(model, bodies)
    data = scene.nominal_data()
    seen = []  # what each camera sees at the nominal pose, and how near
    look = MeshRenderer(model, cameras)
    try:
        for c, sz in cameras.items():
            pixel = 2.0 * np.tan(np.radians(model.cam_fovy[model.camera(c).id]) / 2.0) / image_size(sz, c).height
            seen.append((look.segmentation(data, c), look.depth(data, c, empty=np.inf), pixel))
    finally:
        look.close()
    ids = [model.camera(c).id for c in cameras]
    eyes = Eyes(np.asarray(data.cam_xpos[ids], np.float64).reshape(-1, 3), np.array([p for _, _, p in seen]), data)
    f = faithful_splats(model, geom_spacings(model, geoms, seen, spacing), geoms, max_splats=max_splats, eyes=eyes,
                        cap=spacing, edge=edge)
    splats = Splats.from_rgb(f.means, f.quats, f.scales, opacity * f.rgba[:, 3], f.rgba[:, :3])
    return MadeSplats(splats, f.body.astype(np.int32), f.geom.astype(np.int32), f.normals.astype(np.float32),
                      geom_materials(model, f.geom), f.texture, f.gouraud, f.vertex_geom.astype(np.int32))


def recoloured(rgb: np.ndarray, made: np.ndarray, now: np.ndarray) -> np.ndarray:
    """Lighting vertices' colours ``rgb`` (K, 3), made when their geoms' rgba were ``made`` (K, 4), for the rgba
    ``now`` (K, 4): each channel scaled by now / made (kept where made is 0), clipped to [0, 1]."""
    before = made[:, :3]
    ratio = np.where(before > 1e-6, now[:, :3] / np.maximum(before, 1e-6), 1.0)
    return np.clip(rgb * ratio, 0.0, 1.0)


def camera_views(model: mujoco.MjModel, data: mujoco.MjData, camera: int, width: int, height: int) -> Views:
    """The rasterizer's one view (OpenCV pose and pinhole intrinsics) of model camera ``camera`` at ``data``."""
    from .raster import Views

    K = intrinsics_matrix(model, camera, width, height)
    return Views(opencv_rotation(data, camera)[None], data.cam_xpos[camera][None].copy(),
                 np.array([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]]), np.zeros(1, np.int32))


class TwinRenderer:
    """Renders the cameras of a compiled ``Scene``: ``rgb(data, camera)``, ``depth(data, camera)``.

    ``sizes`` maps model camera names to their :class:`ImageSize`; ``modes`` maps them to mesh/splat/hybrid
    (default: the scene's camera modes, mesh for robot cameras), or one mode string for all.
    ``device`` is the Warp device of the splat rasterizer ("cpu", "cuda:0"; default Warp's).
    """

    def __init__(self, scene: Scene, sizes: dict[str, ImageSize], modes: dict[str, str] | str | None = None,
                 device: str | None = None, spacing: float = DEFAULT_SPACING, max_splats: int = DEFAULT_MAX_SPLATS,
                 depth: bool = False):
        self.scene = scene
        self.model = scene.model
        self.sizes = {cam: image_size(size, f"camera {cam!r} size") for cam, size in sizes.items()}
        declared = {c.name: c.mode for c in scene.spec.cameras}
        if isinstance(modes, str) or modes is None:
            self.modes = {c: (modes or declared.get(c, "mesh")) for c in self.sizes}
        else:
            self.modes = {c: modes.get(c, declared.get(c, "mesh")) for c in self.sizes}
        for cam, mode in self.modes.items():
            if mode not in RENDER_MODES:
                raise ValueError(f"camera {cam!r}: render mode {mode!r} is not one of {', '.join(RENDER_MODES)}")
        self.mesh = MeshRenderer(self.model, self.sizes)
        self.backgrounds: dict[str, Background] = scene_backgrounds(scene, self.sizes)
        cal = scene.appearance.cameras if scene.appearance is not None else {}
        self.colours: dict[str, ColourTransform] = {c: t for c, t in cal.items() if c in self.sizes}
        self._device, self._spacing, self._max = device, spacing, max_splats
        self._with_depth = depth  # splat frames also compute depth (else only when depth() asks)
        self._raster = None
        self._backdrop, self._backdrop_hide = False, np.zeros(0, np.int32)
        self._splats: SceneSplats | None = None
        self._made: MadeSplats | None = None
        self._hidden = np.zeros(0, np.int32)
        self._last: tuple | None = None
        if any(m != "mesh" for m in self.modes.values()):
            self._build_splats()

    # ---- splats
    def _build_splats(self) -> None:
        from .raster import SplatRasterizer

        scans = scan_splats(self.scene)
        scanned = sorted({b for b, _ in scans})
        parts = [s for _, s in scans]
        body = [np.full(len(s), b, np.int32) for b, s in scans]
        geom = [np.full(len(s), -1, np.int32) for _, s in scans]
        n_scan = sum(len(s) for s in parts)
        made = None
        if "splat" in self.modes.values():
            others = [b for b in range(self.model.nbody) if b not in scanned]
            splat_cams = {c: sz for c, sz in self.sizes.items() if self.modes[c] == "splat"}
            made = mesh_splats(self.scene, others, self._spacing, self._max, cameras=splat_cams)
            if len(made):  # the rasterizer reads their texture as their colour, lit by the Gouraud vertices
                # the colours they were made with: later colours (a scene's randomization) scale these
                self._rgba_made = self.model.geom_rgba[made.vertex_geom].astype(np.float32)
                s = made.splats
                parts.append(Splats.from_rgb(s.means, s.quats, s.scales, s.opacities, made.texture))
                body, geom = body + [made.body], geom + [made.geom]
            else:
                made = None
            # the infinite ground (planes) is drawn behind the splats by the mesh renderer
            planes = self.model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
            self._backdrop_hide = np.flatnonzero(~planes).astype(np.int32)
            self._backdrop = bool(planes.any())
        if not sum(len(p) for p in parts):  # hybrid without scans: the meshes are the whole picture
            self.modes = {c: "mesh" if m == "hybrid" else m for c, m in self.modes.items()}
            return
        splats = Splats.concat(parts)
        self._splats = SceneSplats(splats, np.concatenate(body), np.concatenate(geom))
        # in hybrid mode the mesh renderer leaves out the bodies that have scans
        self._hidden = np.flatnonzero(np.isin(self.model.geom_bodyid, scanned)).astype(np.int32)
        self._made = made
        self._rgba_now: np.ndarray | None = None
        self._lights: bytes | None = None
        gouraud = surfels = None
        if made is not None:  # scans first: no triangle, no surfel
            g = made.gouraud
            gouraud = Gouraud(g.body, g.points, g.normals, g.rgb, g.materials,
                              np.concatenate([np.full((n_scan, 3), -1), g.corners]),
                              np.concatenate([np.zeros((n_scan, 2)), g.bary]),
                              np.concatenate([np.zeros((n_scan, 2, 3)), g.grads]),
                              np.concatenate([np.zeros(n_scan, int), g.cuts]))
            surfels = np.r_[np.zeros(n_scan, bool), np.ones(len(made), bool)]
        self._raster = SplatRasterizer(splats, body=self._splats.body, device=self._device, cull_back=True,
                                       surfels=surfels, gouraud=gouraud)

    def _light_key(self, data: mujoco.MjData) -> bytes:
        """Everything :func:`lighting.light_rows` reads, as one key."""
        m, head = self.model, self.model.vis.headlight
        return b"".join(np.asarray(x, np.float64).tobytes() for x in (
            data.light_xdir, data.light_xpos, m.light_diffuse, m.light_ambient, m.light_specular, m.light_active,
            m.light_attenuation, m.light_cutoff, m.light_exponent, head.ambient, head.diffuse, head.specular,
            head.active))

    def _update_colors(self) -> None:
        """Splats made from meshes take the geoms' current rgba (scenes randomize colours per episode): their
        lighting vertices' colours, relative to the rgba they were made with."""
        made = self._made
        if made is None:
            return
        now = self.model.geom_rgba[made.vertex_geom].astype(np.float32)
        if self._rgba_now is not None and np.array_equal(now, self._rgba_now):
            return
        self._rgba_now = now
        self._raster.set_vertex_colors(recoloured(made.gouraud.rgb, self._rgba_made, now))

    def _render_splats(self, data: mujoco.MjData, camera: str, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        depth = depth or self._with_depth
        lights = self._light_key(data)
        key = (camera, depth, id(data), data.time, data.qpos.tobytes(), self.model.geom_rgba.tobytes(),
               self.model.cam_pos.tobytes(), self.model.cam_quat.tobytes(), self.model.body_pos.tobytes(), lights)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        self._update_colors()
        lit = self._raster.shaded or self._raster.gouraud
        if lit and self._lights != lights:  # scenes randomize the lights per episode
            self._lights = lights
            self._raster.set_light_rows(*light_rows(self.model, data))
        w, h = self.sizes[camera].width, self.sizes[camera].height
        views = camera_views(self.model, data, mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera), w, h)
        mesh_depth = mesh_rgb = None
        if self.modes[camera] == "hybrid":
            mesh_rgb = self.mesh.rgb(data, camera, hide=self._hidden).astype(np.float32)[None] / 255.0
            mesh_depth = self.mesh.depth(data, camera, hide=self._hidden, empty=np.inf)[None]
        elif self._backdrop:
            mesh_rgb, mesh_depth = (x[None] for x in self.backdrop(data, camera))
        f = self._raster.render(views, w, h, body_pos=data.xpos, body_quat=data.xquat,
                                mesh_depth=mesh_depth, mesh_rgb=mesh_rgb, depth=depth)
        out = (f.rgb_uint8()[0], None if f.depth is None else f.depth[0])
        self._last = (key, out)
        return out

    def backdrop(self, data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """What the splats of a splat-mode camera are composited onto: the mesh render of the scene's planes
        alone (the infinite ground, its lighting and the empty background MuJoCo clears to), as (float32 RGB
        (H, W, 3) in [0, 1], z depth (H, W) in metres, inf where no plane is seen)."""
        rgb = self.mesh.rgb(data, camera, hide=self._backdrop_hide).astype(np.float32) / 255.0
        return rgb, self.mesh.depth(data, camera, hide=self._backdrop_hide, empty=np.inf)

    # ---- the MeshRenderer interface
    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """uint8 (H, W, 3): the camera in its mode, before its colour transform and background."""
        if self.modes[camera] == "mesh":
            return self.mesh.rgb(data, camera)
        return self._render_splats(data, camera, depth=False)[0]

    def foreground(self, data: mujoco.MjData, camera: str) -> np.ndarray | None:
        """bool (H, W): the pixels a camera with a background keeps from the render (None: no background)."""
        bg = self.backgrounds.get(camera)
        return None if bg is None else bg.mask(self.mesh.segmentation(data, camera))

    def rgb(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """uint8 (H, W, 3): the camera as the twin shows it: rendered, its calibrated colour transform applied, and
        its background photo put in where no robot or object is seen (each if it has one)."""
        img = self.render(data, camera)
        colour = self.colours.get(camera)
        if colour is not None:
            img = colour.apply(img)
        bg = self.backgrounds.get(camera)
        if bg is not None:
            img = bg.composite(img, self.mesh.segmentation(data, camera))
        return img

    def depth(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """float32 (H, W) z depth in metres; :data:`NO_DEPTH` (0) where nothing is seen, in every mode."""
        if self.modes[camera] == "mesh":
            return self.mesh.depth(data, camera, empty=NO_DEPTH)
        return self._render_splats(data, camera, depth=True)[1]

    def segmentation(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        return self.mesh.segmentation(data, camera)

    def render_all(self, data: mujoco.MjData, cameras: list[str] | None = None) -> dict[str, np.ndarray]:
        return {c: self.rgb(data, c) for c in (cameras or list(self.sizes))}

    @property
    def rasterizer(self) -> SplatRasterizer | None:
        """The splat rasterizer of the cameras in splat or hybrid mode (None when every camera renders meshes)."""
        return self._raster

    @property
    def made(self) -> MadeSplats | None:
        """The splats made from meshes (splat mode), None without."""
        return self._made if self._splats is not None else None

    @property
    def rgba_made(self) -> np.ndarray | None:
        """(K, 4) the rgba of each lighting vertex's geom when the made splats were made (their colours scale from
        it, :func:`recoloured`), None without made splats."""
        return self._rgba_made if self.made is not None else None

    def forget_shading(self) -> None:
        """The rasterizer's lights and vertex colours were replaced (per-world ones, ``DeviceSplats``): the next
        render sets this renderer's own again."""
        self._lights = None
        self._rgba_now = None
        self._last = None

    def mesh_layer_hidden(self, camera: str) -> np.ndarray | None:
        """The geoms left out of the mesh render a splat or hybrid camera's splats are composited onto (hybrid:
        the scanned bodies'; splat: every geom but the planes), or None where no mesh render is composited (a splat
        camera in a scene without planes)."""
        mode = self.modes[camera]
        if mode == "hybrid":
            return self._hidden
        if mode == "splat" and self._backdrop:
            return self._backdrop_hide
        return None

    @property
    def splat_count(self) -> int:
        return 0 if self._splats is None else len(self._splats.splats)

    def close(self) -> None:
        self.mesh.close()
