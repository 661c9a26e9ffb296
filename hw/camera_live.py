"""Optional live camera through OpenCV (a webcam index, a V4L2 device path or a video file).

``cv2.VideoCapture.read`` blocks until the next frame, so a background thread grabs frames and keeps only the newest
``max_queue``; :meth:`CameraCapture.poll` hands them over as :class:`hw.records.CameraFrame` stamped on the live
app's clock at the moment the frame was returned by the driver. ``rate_hz`` thins the stream (the recorder need not
store 30 images a second); a video file is read at its own frame rate and ends the stream at its end.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

from pydantic import Field, field_validator

from hw.config_base import StrictConfig
from hw.errors import ReaderError
from hw.records import CameraFrame

__all__ = ["CameraCapture", "CameraLiveConfig", "CameraLiveError"]


class CameraLiveError(ReaderError):
    """The camera could not be opened or stopped delivering frames."""


class CameraLiveConfig(StrictConfig):
    """device: camera index (0 = first webcam), a device path (``/dev/video0``) or a video file."""

    device: int | str = 0
    width_px: int | None = Field(1280, gt=0)
    height_px: int | None = Field(720, gt=0)
    rate_hz: float = Field(5.0, gt=0.0, le=120.0, description="frames handed over per second (at most)")
    camera_id: str = "cam0"
    max_queue: int = Field(4, ge=1)

    @field_validator("device")
    @classmethod
    def _device(cls, v):
        # OpenCV's VideoCapture(-1) (any camera) crashes the process (SIGSEGV) where no camera is found
        if isinstance(v, int) and v < 0:
            raise ValueError(f"camera index must be 0 or more (got {v}); or a device path such as /dev/video0")
        if isinstance(v, str) and not v.strip():
            raise ValueError("camera device path is empty")
        return v


class CameraCapture:
    """A camera read by a background thread; call :meth:`poll` from the live loop."""

    def __init__(self, config: CameraLiveConfig | None = None, clock_ns: Callable[[], int] = time.monotonic_ns):
        self.config = config or CameraLiveConfig()
        self.clock_ns = clock_ns
        self._cap = None
        self._frames: deque[CameraFrame] = deque(maxlen=self.config.max_queue)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_grabbed = 0
        self.frames_dropped = 0
        self.ended = False
        self.error: str | None = None

    def open(self) -> CameraCapture:
        import cv2

        c = self.config
        # OpenCV's own "[ WARN ...] can't open camera by index" lines would come before (and say less than) ours
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        try:
            cap = cv2.VideoCapture(c.device)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not cap.isOpened():
            raise CameraLiveError(f"cannot open camera {c.device!r} with OpenCV")
        if isinstance(c.device, int):
            if c.width_px:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width_px)
            if c.height_px:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height_px)
        self._cap = cap
        self._file_fps = cap.get(cv2.CAP_PROP_FPS) if isinstance(c.device, str) and not c.device.startswith("/dev/") else 0
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        period_ns = int(1e9 / self.config.rate_hz)
        next_ns = 0
        file_period = 1.0 / self._file_fps if self._file_fps and self._file_fps > 0 else 0.0
        while not self._stop.is_set():
            t_read = time.monotonic()
            ok, img = self._cap.read()
            if not ok:
                self.ended = True
                if not file_period:
                    self.error = "camera stopped delivering frames"
                return
            t = self.clock_ns()
            self.frames_grabbed += 1
            if t >= next_ns:
                next_ns = t + period_ns
                frame = CameraFrame(t, img, self.config.camera_id)
                with self._lock:
                    if len(self._frames) == self._frames.maxlen:
                        self.frames_dropped += 1
                    self._frames.append(frame)
            if file_period:  # a file plays at its own rate, not as fast as it decodes
                rest = file_period - (time.monotonic() - t_read)
                if rest > 0:
                    self._stop.wait(rest)

    def poll(self) -> list[CameraFrame]:
        """The frames grabbed since the last call (oldest first)."""
        with self._lock:
            out = list(self._frames)
            self._frames.clear()
        return out

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> CameraCapture:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
