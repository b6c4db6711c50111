"""Cameras: the interface the capture sequences use, a simulated camera, and gphoto2.

A camera gives linear float32 frames (H, W, 3), in full-scale raw units between its black and
white level, and describes itself for the manifest (``info()`` is the ``camera`` object of
SPEC section 4).

``SimulatedCamera`` renders what the simulated rig would show: it reads the dome's *current*
pattern back over USB (``Dome.get_pattern``), recognizes the condition it shows (full_on, a
gradient or its complement, the flash, one light, all dark) and renders that condition of a
ground-truth height map through ``services.simulate`` (polarization-preserving specular and
single scattering, depolarized subsurface; the light's polarizer state picks the parallel or
cross image), scaled by the emitted power, then through the camera model (exposure, shot and
read noise, 14-bit quantization, clipping). A pattern that is no named condition is rendered,
on rigs with discrete lights, as the sum of its lights' one-light images (light transport is
linear). So the frame follows the dome: a sequence that sets the wrong pattern gets the wrong
frame, and one that forgets to TRIGGER gets a dark frame, as it would on the rig.

``GPhoto2Camera`` drives a tethered camera through the python-gphoto2 module, or the
``gphoto2`` command line tool, where either is installed. It is optional and not exercised
by the tests (there is no camera here); see docs/capture-agent.md.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Protocol

import numpy as np


class CameraError(Exception):
    """The camera failed to take or deliver a frame."""


class Camera(Protocol):
    def capture(self, exposure_s: float) -> np.ndarray:
        """One linear float32 (H, W, 3) frame exposed for ``exposure_s`` seconds."""

    def info(self) -> dict[str, Any]:
        """The manifest's ``camera`` object (pixel_size_um, width, height, levels, view)."""

    def close(self) -> None: ...


class SimulatedCamera:
    """A camera looking at a simulated skin patch under the (simulated) dome.

    Parameters
    ----------
    dome : the ``capture_agent.dome.Dome`` whose pattern lights the patch.
    rig : the ``services.rigs.Rig`` (calibration of the dome's channels).
    height_um : (H, W) ground-truth heights in micrometres; default a procedural patch of
        ``size`` pixels from ``services.skin.generate_skin`` for ``region``.
    size, region : the default patch.
    pixel_size_um : the camera's pixel pitch on the skin.
    exposure_s : the full_on exposure at which the brightest 0.1 % of pixels sit at
        ``level`` of full scale (the camera's sensitivity is set from it).
    noise : ``realistic`` (shot, read, quantization) or ``none``.
    motion_px : RMS subject translation between frames, in pixels.
    seed : the patch, its albedo maps, the noise and the motion.
    """

    def __init__(self, dome: Any, rig: Any, *, height_um: np.ndarray | None = None, size: int = 64,
                 region: str = "forehead", pixel_size_um: float = 7.0, exposure_s: float = 0.01,
                 level: float = 0.45, noise: str = "realistic", motion_px: float = 0.0, seed: int = 0):
        from capture_agent.channels import channel_layout
        from services import simulate
        from services.skin import generate_skin

        if noise not in ("realistic", "none"):
            raise ValueError(f"noise must be 'realistic' or 'none', got {noise!r}")
        self.dome = dome
        self.rig = rig
        self.layout = channel_layout(rig)
        self.pixel_size_um = float(pixel_size_um)
        ss = np.random.SeedSequence(int(seed))
        s_skin, s_albedo, s_noise, s_motion = ss.spawn(4)
        if height_um is None:
            height_um = generate_skin((size, size), region=region, pixel_size_um=self.pixel_size_um,
                                      seed=np.random.default_rng(s_skin))
        self.height_um = np.asarray(height_um, np.float32)
        if self.height_um.ndim != 2:
            raise ValueError(f"height_um must be 2-D, got shape {self.height_um.shape}")
        self.albedo = simulate.default_albedo_maps(self.height_um, pixel_size_um=self.pixel_size_um,
                                                   seed=np.random.default_rng(s_albedo))
        self.noise = noise
        self.motion_px = float(motion_px)
        self._rng = np.random.default_rng(s_noise)
        self._motion_rng = np.random.default_rng(s_motion)
        self._cache: dict[Any, Any] = {}
        self.frames_taken = 0
        full = self._render(simulate.Condition("full_on") if self.layout.lights.size else None)
        pol = "parallel" if getattr(rig, "polarized", True) else "none"
        peak = float(np.percentile(full.image(pol).max(axis=-1), 99.9)) if full is not None else 1.0
        self.camera_model = simulate.CameraModel(sensitivity=level / (max(peak, 1e-12) * exposure_s))
        self.last_condition: dict[str, Any] | None = None
        self._exposures_seen = dome.status().exposures

    # -- manifest --------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        h, w = self.height_um.shape
        info = {"pixel_size_um": self.pixel_size_um, "width": int(w), "height": int(h),
                "black_level": 0.0, "white_level": 1.0, "view": [0.0, 0.0, 1.0]}
        if self.noise == "realistic":  # the sensor's noise, as a rig declares it from its camera's
            cam = self.camera_model  # data sheet (the exemplar check's noise model)
            info.update(full_well_e=float(cam.full_well_e), read_noise_e=float(cam.read_noise_e),
                        bits=int(cam.bits), averaged_shots=int(cam.averaged_shots))
        return info

    def describe(self) -> str:
        return f"simulated ({self.noise} noise, sensitivity {self.camera_model.sensitivity:.4g})"

    def radiometric_calibration(self) -> dict[str, Any]:
        """``calibration.radiometric`` for the manifest: a diffuse white standard (reflectance
        0.99) under this dome's full-on pattern through this camera
        (``services.simulate.white_standard_record``), as a studio measures a Spectralon tile;
        with it the measured albedos are reflectance (docs/measurement.md section 3.5)."""
        from services import simulate

        return simulate.white_standard_record(self.rig, self.camera_model)

    def close(self) -> None:
        self._cache.clear()

    # -- rendering -------------------------------------------------------------------------
    def _render(self, cond: Any):
        from services import simulate

        if cond is None:
            return None
        key = (cond.name, cond.light, cond.direction)
        if key not in self._cache:
            spec, diff, ss = self.albedo
            self._cache[key] = simulate.render_conditions(
                self.height_um, rig=self.rig, conditions=[cond], pixel_size_um=self.pixel_size_um,
                specular_albedo=spec, diffuse_albedo=diff, single_scatter_albedo=ss)[0]
        return self._cache[key]

    def radiance(self, pattern: Any) -> np.ndarray:
        """Noise-free radiance (H, W, 3) of the patch under a dome pattern."""
        from capture_agent.channels import classify_pattern, pattern_emission
        from services import simulate

        c = classify_pattern(self.layout, pattern)
        self.last_condition = c
        shape = self.height_um.shape + (3,)
        if c is not None and c["condition"] == "dark":
            return np.zeros(shape, np.float32)
        if c is not None:
            name = c["condition"]
            if name == "point":
                cond = simulate.Condition("point", direction=tuple(self.rig.point_light.direction))
            elif name == "olat":
                cond = simulate.Condition("olat", light=c["light"])
            else:
                cond = simulate.Condition(name)
            return self._render(cond).image(c["polarization"]) * np.float32(c["scale"])
        if not self.rig.lights:
            raise CameraError("the dome shows a pattern that is no condition of a continuous led-sphere")
        # Any other pattern: the sum of its lights' one-light images, each in its polarization.
        emitted = pattern_emission(self.layout, pattern) / np.maximum(self.layout.intensities, 1e-12)
        out = np.zeros(shape, np.float32)
        for ch, level in enumerate(emitted):
            if level <= 0:
                continue
            pol = pattern.polarizers[ch].manifest_name
            if ch == self.layout.flash:
                cond = simulate.Condition("point", direction=tuple(self.rig.point_light.direction))
            else:
                cond = simulate.Condition("olat", light=self.layout.light_ids[ch])
            out += self._render(cond).image(pol) * np.float32(level)
        return out

    def capture(self, exposure_s: float) -> np.ndarray:
        from services import simulate

        if not exposure_s > 0:
            raise ValueError(f"exposure_s must be > 0, got {exposure_s}")
        # The dome lights the patch only inside a triggered exposure window: without a
        # TRIGGER since the last frame the camera sees a dark patch, as on the rig.
        exposures = self.dome.status().exposures
        fired = exposures > self._exposures_seen
        self._exposures_seen = exposures
        if fired:
            radiance = self.radiance(self.dome.get_pattern())
        else:
            self.last_condition = {"condition": "dark", "polarization": "none", "light": None, "scale": 0.0}
            radiance = np.zeros(self.height_um.shape + (3,), np.float32)
        if self.motion_px > 0 and self.frames_taken > 0:
            dx, dy = self._motion_rng.normal(0.0, self.motion_px / math.sqrt(2.0), size=2)
            radiance = _shift(radiance, float(dx), float(dy))
        self.frames_taken += 1
        return simulate.apply_camera(radiance, exposure_s=float(exposure_s), camera=self.camera_model,
                                     noise=self.noise, rng=self._rng)


def _shift(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    import cv2

    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    out = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LANCZOS4,
                         borderMode=cv2.BORDER_REFLECT_101)
    return np.maximum(out.reshape(img.shape), 0.0)


# -- gphoto2 ------------------------------------------------------------------------------------
def gphoto2_available() -> bool:
    """Whether the python-gphoto2 module or the ``gphoto2`` tool is installed."""
    try:
        import gphoto2  # noqa: F401

        return True
    except ImportError:
        return shutil.which("gphoto2") is not None


def _shutter_string(exposure_s: float) -> str:
    if exposure_s >= 1:
        return f"{exposure_s:g}"
    return f"1/{round(1 / exposure_s)}"


class GPhoto2Camera:
    """A tethered camera through gphoto2 (optional; untested here: no camera on this machine).

    The dome's sync output is wired to the camera's flash sync (X-sync) or remote release, so
    the dome's exposure window covers the shutter. ``capture`` sets the shutter speed, takes a
    picture, downloads the raw file, and decodes it with OpenImageIO (LibRaw) to linear RGB
    without white balance, gamma or brightening; black and white levels come from the raw
    file, so frames are in full scale (black 0, white 1).

    Parameters
    ----------
    pixel_size_um : the lens's magnification on the skin, from a calibration target.
    port : gphoto2 port (``usb:001,004``); default the first camera.
    """

    def __init__(self, *, pixel_size_um: float, port: str | None = None, width: int | None = None,
                 height: int | None = None):
        if not gphoto2_available():
            raise CameraError("gphoto2 is not installed (pip install gphoto2, or apt install gphoto2)")
        self.pixel_size_um = float(pixel_size_um)
        self.port = port
        self._size = (width, height)
        self._gp = None
        self._cam = None
        try:
            import gphoto2 as gp
        except ImportError:
            return  # the command line tool, call by call
        self._gp = gp
        try:
            self._cam = gp.Camera()
            self._cam.init()
        except gp.GPhoto2Error as exc:
            raise CameraError(f"no camera answers gphoto2: {exc}") from None

    def info(self) -> dict[str, Any]:
        w, h = self._size
        if w is None or h is None:
            raise CameraError("take one frame first, or give width and height")
        return {"pixel_size_um": self.pixel_size_um, "width": w, "height": h,
                "black_level": 0.0, "white_level": 1.0, "view": [0.0, 0.0, 1.0]}

    def describe(self) -> str:
        return "gphoto2"

    def _set_shutter(self, exposure_s: float) -> None:
        value = _shutter_string(exposure_s)
        if self._cam is not None:
            cfg = self._cam.get_config()
            node = cfg.get_child_by_name("shutterspeed")
            node.set_value(value)
            self._cam.set_config(cfg)
        else:
            self._run(["--set-config", f"shutterspeed={value}"])

    def _run(self, args: list[str]) -> None:
        cmd = ["gphoto2", *(["--port", self.port] if self.port else []), *args]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
        if res.returncode != 0:
            raise CameraError(f"{' '.join(cmd)} failed: {res.stderr.strip()[:300]}")

    def capture(self, exposure_s: float) -> np.ndarray:
        self._set_shutter(exposure_s)
        with tempfile.TemporaryDirectory(prefix="microgeo-gphoto2-") as tmp:
            dest = Path(tmp) / "frame"
            if self._cam is not None:
                gp = self._gp
                where = self._cam.capture(gp.GP_CAPTURE_IMAGE)
                suffix = Path(where.name).suffix
                dest = dest.with_suffix(suffix)
                self._cam.file_get(where.folder, where.name, gp.GP_FILE_TYPE_NORMAL).save(str(dest))
            else:
                self._run(["--capture-image-and-download", "--force-overwrite",
                           "--filename", str(dest) + ".%C"])
                found = sorted(Path(tmp).glob("frame.*"))
                if not found:
                    raise CameraError("gphoto2 downloaded no file")
                dest = found[0]
            pixels = _decode_raw(dest)
        self._size = (pixels.shape[1], pixels.shape[0])
        return pixels

    def close(self) -> None:
        if self._cam is not None:
            self._cam.exit()
            self._cam = None


def _decode_raw(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    # Linear camera RGB: no white balance, no auto-brightening, no gamma (OpenImageIO's LibRaw).
    config.attribute("raw:ColorSpace", "linear")
    config.attribute("raw:use_camera_wb", 0)
    config.attribute("raw:auto_bright", 0)
    config.attribute("raw:Demosaic", "AHD")
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise CameraError(f"{path.name}: cannot decode ({oiio.geterror()})")
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, 3, "float")
    finally:
        inp.close()
    if px is None:
        raise CameraError(f"{path.name}: cannot read pixels")
    return np.asarray(px, np.float32).reshape(spec.height, spec.width, 3)
