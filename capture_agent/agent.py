"""The capture agent: capture sessions into the spool, and push the spool to the API.

``Agent`` ties the parts together for the command line (``microgeo agent ...``) and for
programs that embed the agent::

    agent = Agent()                                   # settings from the environment
    s = agent.capture("dome12", subject="S1", region="forehead", simulated=True)
    report = agent.push()                             # create, upload, commit, verify
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

from capture_agent.config import AgentSettings
from capture_agent.spool import Spool, SpooledSession, SpoolState
from capture_agent.uploader import PushReport, Uploader
from services.progress import Progress

log = logging.getLogger(__name__)


class Agent:
    """One agent home: its spool, dome, camera and uploader.

    Parameters
    ----------
    settings : the agent settings (default: from the environment).
    """

    def __init__(self, settings: AgentSettings | None = None):
        self.settings = settings or AgentSettings()
        self.settings.home.mkdir(parents=True, exist_ok=True)
        self.spool = Spool(self.settings.home)

    def close(self) -> None:
        self.spool.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- capture ---------------------------------------------------------------------------
    def open_dome(self, rig: Any, *, simulated: bool = False, backend: Any = None,
                  serial: str | None = None, time_scale: float = 1.0):
        """The dome for ``rig``: the simulated one (a pyusb backend) or the first on USB."""
        from capture_agent.channels import channel_layout
        from capture_agent.dome import Dome

        if backend is None and simulated:
            from capture_agent.simdome import SimulatedDomeBackend

            backend = SimulatedDomeBackend(n_lights=channel_layout(rig).n_channels, time_scale=time_scale)
        return Dome.open(backend=backend, serial=serial, rig=rig)

    def capture(self, rig: Any, *, subject: str, region: str, simulated: bool = False, size: int = 64,
                kind: str | None = None, exposure_s: float = 0.01, seed: int = 0,
                height_um: Any = None, pixel_size_um: float = 7.0, backend: Any = None,
                serial: str | None = None, camera: Any = None, noise: str = "realistic",
                progress: Progress | None = None) -> SpooledSession:
        """Run a capture sequence and spool the session (see ``capture_agent.sequences``).

        With ``simulated``, the dome is the simulated USB device and the camera the
        simulated one (a ``size`` x ``size`` procedural patch of ``region``, or ``height_um``);
        otherwise the dome on USB and ``camera`` (default gphoto2).
        """
        from capture_agent.camera import GPhoto2Camera, SimulatedCamera
        from capture_agent.sequences import capture_session
        from services.rigs import load_rig

        rig = load_rig(rig)
        dome = self.open_dome(rig, simulated=simulated, backend=backend, serial=serial)
        try:
            if camera is None:
                if simulated or backend is not None:
                    camera = SimulatedCamera(dome, rig, height_um=height_um, size=size, region=region,
                                             pixel_size_um=pixel_size_um, exposure_s=exposure_s,
                                             noise=noise, seed=seed)
                else:
                    camera = GPhoto2Camera(pixel_size_um=pixel_size_um)
            return capture_session(dome, camera, rig, self.spool, subject=subject, region=region,
                                   station=self.settings.station, kind=kind, exposure_s=exposure_s,
                                   progress=progress)
        finally:
            dome.close()

    # -- push ------------------------------------------------------------------------------
    def uploader(self, **kwargs: Any) -> Uploader:
        return Uploader(self.settings, self.spool, **kwargs)

    def push(self, *, progress: Progress | None = None, **kwargs: Any) -> PushReport:
        """Push every pending session once (see ``capture_agent.uploader``)."""
        with self.uploader(**kwargs) as up:
            return up.push_all(progress=progress)

    def watch(self, *, stop: threading.Event | None = None, progress: Progress | None = None,
              on_report: Callable[[PushReport], None] | None = None, **kwargs: Any) -> None:
        """Push, then wait ``watch_interval_s`` and push again, until ``stop`` is set."""
        stop = stop or threading.Event()
        with self.uploader(**kwargs) as up:
            while not stop.is_set():
                self.spool.recover()
                if self.spool.sessions(pending=True):
                    report = up.push_all(progress=progress)
                    if on_report is not None:
                        on_report(report)
                stop.wait(self.settings.watch_interval_s)

    def sessions(self) -> list[SpooledSession]:
        return self.spool.sessions()

    def pending(self) -> list[SpooledSession]:
        return self.spool.sessions(pending=True)

    def folder(self, local_id: str) -> Path:
        return self.spool.session(local_id).folder

    @staticmethod
    def finished(s: SpooledSession) -> bool:
        return s.state in (SpoolState.verified, SpoolState.deleted)
