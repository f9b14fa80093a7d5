"""Headless offscreen rendering of the simulator's cameras: navigation RGB, depth and segmentation, inspection RGB.

Backend. :class:`CameraRenderer` makes its own headless OpenGL context (MuJoCo's EGL or OSMesa context classes),
so it works whatever ``MUJOCO_GL`` was when ``mujoco`` was imported: ``MUJOCO_GL=egl|osmesa`` picks one; unset,
EGL is used when the system's libEGL offers a device (Mesa's software device counts: that is what this machine
has) and OSMesa otherwise (Debian: ``apt-get install libosmesa6``; ``make install`` installs it when missing).
EGL falls back to OSMesa when its binding cannot load. PyOpenGL binds one platform per process, so once a context
of one kind exists the other cannot be loaded; the error then says which variable to set. :func:`import_mujoco`
also sets ``MUJOCO_GL`` (when unset, before the first import) so that MuJoCo's own ``Renderer`` works alongside.

Threads. An EGL (or OSMesa) context is current in one thread; a renderer used from another thread would render
garbage or crash inside the driver. :class:`CameraRenderer` records the thread that created it and raises
:class:`SimError` when any other thread calls it: create the environment's renderers in the thread that renders
(the environment creates them lazily on the first render call, in the calling thread).

Depth. One draw gives colour and depth. The depth buffer (reversed Z) is converted to metres along the camera's
optical axis (its -z): planar depth, the pipeline's ``d`` (``tests/test_sim_cameras.py`` checks it against the
analytic distance to a tilted plane). Pixels where nothing was hit (at the far plane) are +inf; the navigation
camera's range limits are applied by the environment.

Segmentation: the geom id seen at each pixel (int32, -1 where no geom: sky).
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import os
import sys
import threading
import weakref

import numpy as np

from microinspect.errors import MissingDependencyError, SimError


def _egl_device_count() -> int:
    """How many EGL devices the system's libEGL offers (0 when there is no usable libEGL)."""
    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        return 0
    try:
        get_proc = egl.eglGetProcAddress
        get_proc.restype = ctypes.c_void_p
        get_proc.argtypes = [ctypes.c_char_p]
        addr = get_proc(b"eglQueryDevicesEXT")
        if not addr:
            return 0
        query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
                                 ctypes.POINTER(ctypes.c_int))(addr)
        n = ctypes.c_int(0)
        if not query(0, None, ctypes.byref(n)):
            return 0
        return int(n.value)
    except (AttributeError, OSError):
        return 0


def _osmesa_available() -> bool:
    return ctypes.util.find_library("OSMesa") is not None


def default_backend() -> str:
    """The headless backend this machine would use: "egl", "osmesa" or "none"."""
    pref = os.environ.get("MUJOCO_GL", "").strip().lower()
    if pref in ("egl", "osmesa"):
        return pref
    if _egl_device_count() > 0:
        return "egl"
    return "osmesa" if _osmesa_available() else "none"


def import_mujoco():
    """Import mujoco, first setting ``MUJOCO_GL`` to the headless default when it is unset."""
    if "mujoco" not in sys.modules and not os.environ.get("MUJOCO_GL"):
        backend = default_backend()
        if backend != "none":
            os.environ["MUJOCO_GL"] = backend
    try:
        import mujoco
    except ModuleNotFoundError as e:
        if e.name != "mujoco":
            raise
        raise MissingDependencyError("mujoco", "sim", "the simulator") from None
    except ImportError as e:  # installed but broken (its OpenGL libraries)
        raise SimError(f"mujoco is installed but does not load ({e}); reinstall it with pip install "
                       "'mujoco==4.0.1', and for headless rendering install OSMesa (libosmesa6) or EGL") from None
    return mujoco


#: Sky colours (RGB, float32) at the horizon and the zenith.
_HORIZON = np.array([225.0, 232.0, 240.0], dtype=np.float32)
_ZENITH = np.array([120.0, 160.0, 215.0], dtype=np.float32)

#: Renderers not yet closed: closed at exit (from their thread) before the interpreter tears OpenGL down, which
#: otherwise makes MuJoCo's context destructors print errors.
_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_live_renderers() -> None:
    for r in list(_LIVE):
        try:
            if r._thread == threading.get_ident():
                r.close()
        except Exception:
            pass


def _gl_context_class():
    """(backend name, GLContext class) for a headless context: MUJOCO_GL if it names one, else EGL when an EGL
    device exists, else OSMesa. Falls back from EGL to OSMesa when EGL's Python binding cannot load."""
    pref = os.environ.get("MUJOCO_GL", "").strip().lower()
    if pref in ("egl", "osmesa"):
        order = [pref] + [b for b in ("egl", "osmesa") if b != pref]
    else:
        order = ["egl", "osmesa"] if _egl_device_count() > 0 else ["osmesa", "egl"]
    errors = []
    for name in order:
        if name == "osmesa" and not _osmesa_available():
            errors.append("osmesa: libOSMesa not installed")
            continue
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            else:
                from mujoco.osmesa import GLContext
            return name, GLContext
        except (ImportError, OSError, AttributeError, RuntimeError) as e:
            errors.append(f"{name}: {e}")
    raise SimError(
        "no headless OpenGL backend could be loaded (" + "; ".join(errors) + "). Install one (Debian: apt-get "
        "install libegl1 libosmesa6) and/or set MUJOCO_GL=egl or MUJOCO_GL=osmesa before starting Python"
    )


class CameraRenderer:
    """Offscreen renderer of one MuJoCo camera at one resolution (owns one GL context).

    Args:
        model: the ``mujoco.MjModel``.
        camera_id: the camera to render.
        width, height: image size in pixels (must fit the model's offscreen buffer).
        show_groups: geom groups to draw (default 0-2: the scene; the drone's group 3 stays hidden).
        samples: multisample anti-aliasing of the offscreen buffer (0: none). On a software renderer 4x costs
            twice the time of none; the navigation camera does not need it, an inspection capture may.

    One :meth:`render` call draws the scene once and reads colour and depth from the same pass. Only the thread
    that created it may use it (see the module docstring).
    """

    def __init__(self, model, camera_id: int, width: int, height: int, show_groups=(0, 1, 2), samples: int = 0):
        mujoco = import_mujoco()
        self._mujoco = mujoco
        self._thread = threading.get_ident()
        self._thread_name = threading.current_thread().name
        self._closed = True
        self.width, self.height = int(width), int(height)
        self.camera_id = int(camera_id)
        if self.width > model.vis.global_.offwidth or self.height > model.vis.global_.offheight:
            raise SimError(
                f"renderer: {self.width}x{self.height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}; add <visual><global offwidth=... "
                "offheight=.../></visual> to the MJCF"
            )
        self.backend, ctx_cls = _gl_context_class()
        try:
            self._gl = ctx_cls(self.width, self.height)
            self._gl.make_current()
            # The context takes its multisampling from the model when it is made.
            saved = model.vis.quality.offsamples
            model.vis.quality.offsamples = int(samples)
            try:
                self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50.value)
            finally:
                model.vis.quality.offsamples = saved
        except Exception as e:  # EGL/OSMesa failures surface as assorted exception types
            raise SimError(
                f"could not create an offscreen OpenGL context with {self.backend} ({e}); rerun with "
                "MUJOCO_GL=osmesa (Debian: apt-get install libosmesa6) or MUJOCO_GL=egl"
            ) from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        # Reversed Z (near -> 1, far -> 0) keeps metric depth precise far from the camera.
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scn = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom + 100))
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._model = model
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        for g in show_groups:
            self._opt.geomgroup[g] = 1
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = self.camera_id
        ext = model.stat.extent
        self.far_m = float(model.vis.map.zfar * ext)
        self.near_m = float(model.vis.map.znear * ext)
        # OpenGL perspective terms in float32, as glFrustum has them, for undoing the depth mapping.
        zn, zf = np.float32(self.near_m), np.float32(self.far_m)
        c = -(zf + zn) / (zf - zn)
        d = -(np.float32(2) * zf * zn) / (zf - zn)
        self._c_rev = float(np.float32(-0.5) * c - np.float32(0.5))
        self._d_rev = float(np.float32(-0.5) * d)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._depth = np.empty((self.height, self.width), dtype=np.float32)
        # The skybox would write a finite depth (it is a box some tens of metres out), so it is not drawn; sky
        # pixels (nothing hit) are painted afterwards from the elevation of their rays. Unit ray directions in
        # the MuJoCo camera frame (x right, y up, looking along -z), one flat plane per component.
        self._scn.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        fy = (self.height / 2.0) / np.tan(np.radians(model.cam_fovy[self.camera_id]) / 2.0)
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float32)
        rx, ry = (u - (self.width - 1) / 2.0) / fy, -(v - (self.height - 1) / 2.0) / fy
        norm = np.sqrt(rx * rx + ry * ry + 1.0)
        self._ray_flat = tuple(np.ascontiguousarray(a).ravel() for a in (rx / norm, ry / norm, -1.0 / norm))
        self._closed = False
        _LIVE.add(self)

    def _check(self) -> None:
        if self._closed:
            raise SimError("this renderer was closed")
        if threading.get_ident() != self._thread:
            raise SimError(
                f"a MuJoCo renderer may only be used from the thread that created it (created in thread "
                f"{self._thread_name!r}, called from {threading.current_thread().name!r}): the OpenGL context is "
                "bound to its thread. Create and use the environment's renderers in one thread."
            )

    def render(self, data, *, rgb: bool = True, depth: bool = False):
        """Draw the camera's view of ``data`` once and read colour and depth back from that one pass.

        Returns:
            (rgb (H, W, 3) uint8 or None, depth (H, W) float32 or None): depth in metres along the optical axis,
            +inf where nothing was hit.
        """
        self._check()
        mj = self._mujoco
        self._gl.make_current()
        mj.mjv_updateScene(self._model, data, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL.value, self._scn)
        mj.mjr_render(self._rect, self._scn, self._ctx)
        mj.mjr_readPixels(self._rgb if rgb else None, self._depth, self._rect, self._ctx)
        z = np.flipud(self._depth)
        sky = z <= 0.0  # reversed Z: the cleared far plane reads 0
        out_rgb = None
        if rgb:
            out_rgb = np.flipud(self._rgb).copy()
            if sky.any():
                self._paint_sky(out_rgb, sky, data.cam_xmat[self.camera_id])
        out_d = None
        if depth:
            with np.errstate(divide="ignore"):
                out_d = (self._d_rev / (z.astype(np.float64) + self._c_rev)).astype(np.float32)
            out_d[sky | (out_d >= self.far_m * (1.0 - 1e-4))] = np.inf
        return out_rgb, out_d

    def _paint_sky(self, rgb: np.ndarray, sky: np.ndarray, W_R_mjcam_flat) -> None:
        """Fill the sky pixels of ``rgb`` (contiguous (H, W, 3)) with a gradient from a pale horizon to a blue
        zenith, by the elevation of each pixel's ray. Over the rows that hold sky, whole rows at a time (no gather
        or scatter by index: half the time of indexing the sky pixels), in the float32 arithmetic of the per-pixel
        formula, so every painted value is the formula's."""
        R = np.asarray(W_R_mjcam_flat, dtype=np.float32).reshape(3, 3)
        rows = np.flatnonzero(sky.any(axis=1))
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        w = sky.shape[1]
        X, Y, Z = (a[r0 * w:r1 * w] for a in self._ray_flat)
        up = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z
        np.clip(up, 0.0, 1.0, out=up)
        np.sqrt(up, out=up)
        where = sky[r0:r1].ravel()
        block = rgb[r0:r1].reshape(-1, 3)
        for c in range(3):
            np.copyto(block[:, c], (_HORIZON[c] + (_ZENITH[c] - _HORIZON[c]) * up).astype(np.uint8), where=where)

    def segmentation(self, data) -> np.ndarray:
        """(H, W) int32 geom id at each pixel of the camera's view of ``data``, -1 where no geom was hit."""
        self._check()
        mj = self._mujoco
        self._gl.make_current()
        mj.mjv_updateScene(self._model, data, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL.value, self._scn)
        flags = self._scn.flags
        seg_flag, id_flag = mj.mjtRndFlag.mjRND_SEGMENT, mj.mjtRndFlag.mjRND_IDCOLOR
        old = flags[seg_flag], flags[id_flag]
        flags[seg_flag], flags[id_flag] = 1, 1
        try:
            mj.mjr_render(self._rect, self._scn, self._ctx)
            mj.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        finally:
            flags[seg_flag], flags[id_flag] = old
        img = np.flipud(self._rgb).astype(np.int64)
        segid = img[..., 0] + (img[..., 1] << 8) + (img[..., 2] << 16)
        n = self._scn.ngeom
        lut = np.full(n + 2, -1, dtype=np.int32)
        geom_type = mj.mjtObj.mjOBJ_GEOM
        for i in range(n):
            g = self._scn.geoms[i]
            if g.segid >= 0 and g.objtype == geom_type:
                lut[g.segid + 1] = g.objid
        segid[(segid < 0) | (segid > n + 1)] = 0
        return lut[segid]

    def close(self) -> None:
        """Free the GL context (from the creating thread; a no-op when already closed)."""
        if self._closed:
            return
        self._check()
        with self._gl.as_current():
            self._ctx.free()
        self._gl.free()
        self._closed = True

    def __del__(self):
        # Only the creating thread can free the context; at interpreter shutdown leave it to the OS.
        try:
            if not self._closed and threading.get_ident() == self._thread and sys.meta_path is not None:
                self.close()
        except Exception:
            pass
