"""A session's frames for the measurement: held whole, or summarized for the motion estimator
and streamed from their files in row blocks (docs/measurement.md sections 2 and 8).

In a polarized gradient session with complements, only four frames are read by the later
stages as whole images: the full-on pair (the channel weights, the reference pair's
specular-free registration, the diffuse albedo) and the flash pair (the BRDF rounds). The
other twelve are read and checked in phase ``load`` like every frame, and while each is at
hand its motion summary is taken (:class:`services.motion.FrameSummary`: the grey reduced
level and the full-resolution windows the estimator reads, about 5 MB whatever the frame
size); the frame is then dropped. Phase ``motion`` registers them from their summaries, and
phase ``images`` reads each again block by block, applies its shift to the block (with the
rows above and below that the interpolation reaches, :func:`services.motion.shift_rows`) and
makes the grey images from the blocks. The values are those of whole-frame registration,
bit for bit, whatever the block size.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from services import motion
from services.measure.plan import MeasurementPlan
from services.session import READ_BLOCK_ROWS, Frame, Session

__all__ = ["StreamedFrame", "read_frames", "rows", "streamed"]


def streamed(sess: Session, plan: MeasurementPlan) -> set[str]:
    """The files of the frames the measurement streams (see the module): none unless the
    session is polarized, gradient, with complements."""
    if plan.mode != "gradient" or not plan.polarized or not plan.complements:
        return set()
    whole = {sess.frame("full_on", p).file for p in ("parallel", "cross")}
    if plan.point:
        whole |= {sess.frame("point", p).file for p in ("parallel", "cross")}
    return {f.file for f in sess.frames} - whole


class StreamedFrame(motion.Prediction):
    """A frame that is not held: its motion summary (the estimators read it as a
    :class:`services.motion.Prediction` of one component) and its rows, registered by
    ``warp`` (a translation; None: as captured), decoded from its file block by block.

    :meth:`rows` is meant to be called top to bottom: decoded rows are kept from the lowest
    one a call needed, so a pass holds one block and its margin, not the frame."""

    def __init__(self, sess: Session, frame: Frame, summary: motion.FrameSummary | None,
                 warp: np.ndarray | None = None) -> None:
        self.sess, self.frame, self.summary = sess, frame, summary
        self.shape = (sess.height, sess.width)
        self.warp = np.eye(2, 3) if warp is None else np.asarray(warp, np.float64)
        if not np.allclose(self.warp[:, :2], np.eye(2), atol=1e-12):
            raise ValueError(f"frame {frame.file}: a streamed frame is registered by a translation only")
        self._blocks = None
        self._lo, self._buf, self._next = 0, None, 0

    def aligned(self, warp: np.ndarray) -> StreamedFrame:
        """The frame registered by ``warp`` (its registration's)."""
        return StreamedFrame(self.sess, self.frame, self.summary, warp)

    def _summary(self) -> motion.FrameSummary:
        if self.summary is None:
            raise ValueError(f"frame {self.frame.file}: no motion summary (motion compensation is off)")
        return self.summary

    def reduced(self, f: int) -> np.ndarray:
        return self._summary().reduced(f)

    def region(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        return self._summary().region(y0, y1, x0, x1)

    def _captured(self, lo: int, hi: int) -> np.ndarray:
        """Rows ``lo:hi`` of the frame as captured (decoded in order; an earlier row restarts
        the decoding)."""
        if self._blocks is None or lo < self._lo:
            self._blocks = self.sess.blocks(self.frame, READ_BLOCK_ROWS)
            self._lo, self._buf, self._next = 0, None, 0
        self._drop_above(lo)
        while self._next < hi:
            y0, block = next(self._blocks)
            self._buf = block if self._buf is None else np.concatenate([self._buf, block])
            self._next = y0 + len(block)
            self._drop_above(lo)
        return self._buf[lo - self._lo:hi - self._lo]

    def _drop_above(self, lo: int) -> None:
        """Forget the decoded rows above ``lo`` (not needed again)."""
        if self._buf is None:
            self._lo = self._next
            return
        cut = min(lo, self._next) - self._lo
        if cut > 0:
            self._buf, self._lo = self._buf[cut:], self._lo + cut
        if len(self._buf) == 0:
            self._buf = None

    def close(self) -> None:
        """End the pass: close the file and drop the decoded rows (a later :meth:`rows` reads
        the frame again)."""
        if self._blocks is not None:
            self._blocks.close()
        self._blocks, self._lo, self._buf, self._next = None, 0, None, 0

    def rows(self, y0: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1`` of the registered frame: the shift applied to the block
        (:func:`services.motion.shift_rows`), the values of the whole frame's."""
        dx, dy = float(self.warp[0, 2]), float(self.warp[1, 2])
        return motion.shift_rows(self._captured, self.shape, dx, dy, y0, y1)


def rows(image, y0: int, y1: int) -> np.ndarray:
    """Rows ``y0:y1`` of an aligned frame, held (an array) or streamed (:class:`StreamedFrame`)."""
    return image.rows(y0, y1) if isinstance(image, StreamedFrame) else image[y0:y1]


def read_frames(sess: Session, plan: MeasurementPlan) -> dict[str, np.ndarray | StreamedFrame]:
    """Every frame read and checked (:meth:`Session.pixels`), in the session's order; those
    :func:`streamed` are summarized for the motion estimator (when motion is compensated)
    and dropped, the others held."""
    lazy = streamed(sess, plan)
    th = motion.Thresholds(max_shift_px=plan.max_shift_px)
    out: dict[str, np.ndarray | StreamedFrame] = {}
    for f in sess.frames:
        if f.file in out:
            continue
        px = sess.pixels(f)
        if f.file not in lazy:
            out[f.file] = px
            continue
        summary = motion.FrameSummary(px, th, read_region=partial(sess.region, f)) if plan.compensate_motion else None
        out[f.file] = StreamedFrame(sess, f, summary)
        del px
        sess.release(only={f.file})
    return out
