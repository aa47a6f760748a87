"""Image and video frames: safe PNG reading, a lazy sequential MP4 reader, and writers.

Frames are returned as ``float32`` arrays ``(H, W)`` in ``[0, 1]``: 8-bit images are
divided by 255, 16-bit ones by 65535, colour is converted to luminance with the
ITU-R BT.601 weights (``Y = 0.299 R + 0.587 G + 0.114 B``). With ``colour=True`` a colour
image or video comes as ``(3, H, W)`` RGB instead (a grey one stays ``(H, W)``). Every failure to read a
frame (missing file, truncated or corrupt data, wrong size) raises :class:`FrameError`
naming the file, so the tracker can treat that frame as missing and carry on.

PNGs are opened with Pillow restricted to the PNG decoder, with a pixel budget checked
from the header *before* decoding; videos are decoded with PyAV. Nothing is ever
unpickled.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import numpy as np
from PIL import Image

from torchtrack._files import atomic_target
from torchtrack.errors import SessionError

__all__ = [
    "FrameError",
    "MAX_PIXELS",
    "png_size",
    "read_png",
    "read_mask_png",
    "write_png",
    "write_video",
    "VideoReader",
    "to_luminance",
    "to_float_image",
]

#: Largest image (in pixels) torchtrack decodes: 8192 x 8192. Larger files are refused
#: from their header, before decoding (a guard against decompression bombs).
MAX_PIXELS = 1 << 26

# Pillow's own guard: its warning at MAX_IMAGE_PIXELS and its error at twice that. Keep it
# at least as strict as ours without loosening a stricter value set by the application.
if Image.MAX_IMAGE_PIXELS is None or Image.MAX_IMAGE_PIXELS > MAX_PIXELS:
    Image.MAX_IMAGE_PIXELS = MAX_PIXELS

_BT601 = np.array([0.299, 0.587, 0.114], dtype=np.float64)


class FrameError(SessionError):
    """A frame (image, mask, background or video frame) is missing, unreadable or of the wrong size."""


#: float32 luminance of every 8-bit grey level, as the float64 division below rounds it.
_LUT8 = (np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)


def to_luminance(img: np.ndarray, *, max_value: float) -> np.ndarray:
    """Convert an integer image to float32 luminance in ``[0, 1]``.

    Args:
        img: ``(H, W)`` grey or ``(H, W, C)`` with ``C`` in {2 (grey+alpha), 3 (RGB), 4 (RGBA)}.
        max_value: the white level (255 for 8-bit, 65535 for 16-bit).

    Returns:
        ``(H, W)`` float32 in ``[0, 1]``; alpha is ignored, RGB uses BT.601 weights.
    """
    a = np.asarray(img)
    if a.ndim == 3:
        if a.shape[2] in (1, 2):
            a = a[..., 0]
        elif a.shape[2] in (3, 4):
            a = a[..., :3].astype(np.float64) @ _BT601
        else:
            raise ValueError(f"cannot convert an image with {a.shape[2]} channels to luminance")
    elif a.ndim != 2:
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {a.shape}")
    if a.dtype == np.uint8 and max_value == 255:  # one table lookup: the same values, a third of the time
        return _LUT8[a]
    out = a.astype(np.float64) / float(max_value)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def to_float_image(img: np.ndarray, *, max_value: float, colour: bool) -> np.ndarray:
    """An integer image as float32 in ``[0, 1]``: luminance ``(H, W)``, or with ``colour`` an RGB
    image as ``(3, H, W)`` (alpha ignored; a grey image stays ``(H, W)``)."""
    a = np.asarray(img)
    if not colour or a.ndim != 3 or a.shape[2] not in (3, 4):
        return to_luminance(a, max_value=max_value)
    rgb = np.ascontiguousarray(np.moveaxis(a[..., :3], -1, 0))
    if rgb.dtype == np.uint8 and max_value == 255:
        return _LUT8[rgb]
    return np.clip(rgb.astype(np.float64) / float(max_value), 0.0, 1.0).astype(np.float32)


def _open_png(path: Path) -> Image.Image:
    """Open a PNG (header only) or raise FrameError naming the path."""
    if not path.is_file():
        raise FrameError(path, "missing file" if not path.exists() else "not a file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(path, formats=["PNG"])
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise FrameError(path, f"image larger than the limit of {MAX_PIXELS} pixels") from None
    except Exception as exc:  # Pillow raises many types (UnidentifiedImageError, OSError, SyntaxError, ...)
        raise FrameError(path, f"not a readable PNG ({type(exc).__name__}: {exc})") from None
    w, h = im.size
    if w * h > MAX_PIXELS:
        im.close()
        raise FrameError(path, f"image of {w}x{h} pixels exceeds the limit of {MAX_PIXELS} pixels")
    return im


def png_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` of a PNG from its header, without decoding the pixels.

    Raises:
        FrameError: the file is missing or not a PNG.
    """
    with _open_png(Path(path)) as im:
        return im.size


def _decode(path: Path, size: tuple[int, int] | None) -> tuple[np.ndarray, float]:
    """Decode a PNG into an integer array and its white level."""
    im = _open_png(path)
    try:
        if size is not None and tuple(im.size) != tuple(size):
            raise FrameError(
                path,
                f"image is {im.size[0]}x{im.size[1]} but the camera is {size[0]}x{size[1]} (width x height)",
            )
        try:
            im.load()
            mode = im.mode
            if mode == "P" or mode == "PA":
                im = im.convert("RGBA")
                mode = im.mode
            if mode == "1":
                return np.asarray(im, dtype=np.uint8), 1.0
            if mode in ("L", "LA", "RGB", "RGBA"):
                return np.asarray(im), 255.0
            if mode.startswith("I;16") or mode == "I":
                a = np.asarray(im)
                if mode == "I" and (a.min(initial=0) < 0 or a.max(initial=0) > 65535):
                    raise FrameError(path, "32-bit integer PNG values outside 0..65535")
                return a.astype(np.uint16), 65535.0
        except (FrameError, MemoryError):  # out of memory is not a corrupt frame
            raise
        except Exception as exc:
            raise FrameError(path, f"corrupt or truncated PNG ({type(exc).__name__}: {exc})") from None
        raise FrameError(path, f"unsupported PNG pixel mode {mode!r}")
    finally:
        im.close()


def read_png(path: str | os.PathLike, *, size: tuple[int, int] | None = None, colour: bool = False) -> np.ndarray:
    """Read an 8- or 16-bit PNG as float32 luminance in ``[0, 1]``.

    Args:
        path: the PNG file.
        size: expected ``(width, height)``; a different size is an error.
        colour: return a colour PNG as ``(3, H, W)`` RGB.

    Returns:
        ``(H, W)`` float32 in ``[0, 1]`` (``(3, H, W)`` for a colour PNG with ``colour``).

    Raises:
        FrameError: missing, unreadable, corrupt, too large or wrong-size image.
    """
    a, white = _decode(Path(path), size)
    return to_float_image(a, max_value=white, colour=colour)


def read_mask_png(path: str | os.PathLike, *, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a silhouette PNG (0 / 255, or 0 / 65535) as a boolean mask ``(H, W)``.

    A pixel belongs to the silhouette when its luminance is at least one half.
    """
    return read_png(path, size=size) >= 0.5


def write_png(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write a grey image as PNG, atomically (temporary name, then rename).

    Args:
        path: destination ``.png``.
        img: ``(H, W)`` ``uint8`` (8-bit PNG), ``uint16`` (16-bit PNG) or ``bool`` (0 / 255), or an
            8-bit colour image ``(3, H, W)`` (RGB PNG).
    """
    path = Path(path)
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[0] == 3 and a.dtype == np.uint8:
        with atomic_target(path) as tmp:
            Image.fromarray(np.ascontiguousarray(np.moveaxis(a, 0, -1)), mode="RGB").save(tmp, format="PNG")
        return
    if a.ndim != 2:
        raise ValueError(f"write_png expects an (H, W) grey or (3, H, W) uint8 colour image, got shape {a.shape}")
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    if a.dtype == np.uint8:
        im = Image.fromarray(np.ascontiguousarray(a))
    elif a.dtype == np.uint16:
        im = Image.fromarray(np.ascontiguousarray(a))  # mode I;16
    else:
        raise ValueError(f"write_png expects uint8, uint16 or bool, got {a.dtype}")
    with atomic_target(path) as tmp:
        im.save(tmp, format="PNG")


def _rate(fps: float) -> Fraction:
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be finite and positive, got {fps}")
    return Fraction(float(fps)).limit_denominator(1001)


def write_video(
    path: str | os.PathLike,
    frames: Iterable[np.ndarray],
    fps: float,
    *,
    crf: int = 18,
    lossless: bool = False,
    gop: int | None = None,
) -> int:
    """Encode grey frames as an H.264 MP4 (yuv420p), atomically.

    Args:
        path: destination ``.mp4``.
        frames: iterable of ``(H, W)`` ``uint8`` images (all the same size), or float in ``[0, 1]``.
        fps: frame rate.
        crf: libx264 constant rate factor (ignored when ``lossless``).
        lossless: encode with ``qp=0`` (exact up to the grey/limited-range conversion, +-1 level).
        gop: key-frame interval (``None``: the encoder's default).

    Returns:
        The number of frames written.
    """
    import av

    path = Path(path)
    n = 0
    with atomic_target(path, suffix=".mp4") as tmp:
        with av.open(str(tmp), mode="w", format="mp4") as container:
            stream = None
            for img in frames:
                a = np.asarray(img)
                if a.dtype != np.uint8:
                    if not np.issubdtype(a.dtype, np.floating):
                        raise ValueError(f"write_video expects uint8 or float frames, got {a.dtype}")
                    a = np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
                if a.ndim != 2:
                    raise ValueError(f"write_video expects (H, W) grey frames, got shape {a.shape}")
                if stream is None:
                    h, w = a.shape
                    if w % 2 or h % 2:
                        raise ValueError(f"yuv420p needs an even width and height, got {w}x{h}")
                    stream = container.add_stream("libx264", rate=_rate(fps))
                    stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
                    stream.options = {"qp": "0"} if lossless else {"crf": str(int(crf))}
                    if gop is not None:
                        stream.codec_context.gop_size = int(gop)
                elif a.shape != (stream.height, stream.width):
                    raise ValueError(
                        f"frame {n} is {a.shape[1]}x{a.shape[0]}, expected {stream.width}x{stream.height}"
                    )
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(a), format="gray")
                for packet in stream.encode(frame):
                    container.mux(packet)
                n += 1
            if stream is None:
                raise ValueError("write_video got no frames")
            for packet in stream.encode():
                container.mux(packet)
    return n


class VideoReader:
    """Lazy, sequential reader of one camera's video.

    The container is opened on first use and kept open; reading frame ``k`` right after
    frame ``k - 1`` decodes one frame. Going backwards (or far forwards) seeks to the
    nearest key frame before ``k`` and decodes from there. Frame indices come from the
    presentation time stamps relative to the first frame; if the stamps turn out not to
    be regular, seeking falls back to decoding from the start.

    Args:
        path: the video file.
        size: expected ``(width, height)``, or ``None``.

    Attributes:
        path: the video file.
        n_frames: number of frames (from the container, or counted by decoding).
        size: ``(width, height)`` of the stream.
    """

    #: Forward jumps longer than this seek instead of decoding every frame in between.
    SEEK_AHEAD = 48

    def __init__(self, path: str | os.PathLike, *, size: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self._expected = None if size is None else (int(size[0]), int(size[1]))
        self._container = None
        self._iter = None
        self._next = 0  # index of the frame the iterator yields next
        self._pending = None
        self._first_time: float | None = None
        self._regular = True
        self._probe()

    # -- opening ---------------------------------------------------------------------
    def _fail(self, problem: str, exc: BaseException | None = None):
        if exc is not None:
            detail = getattr(exc, "strerror", None) or str(exc)  # FFmpeg errors repeat the path in str()
            problem = f"{problem} ({type(exc).__name__}: {detail})"
        return FrameError(self.path, problem)

    def _open(self):
        import av

        if not self.path.is_file():
            raise self._fail("missing video file")
        try:
            container = av.open(str(self.path), mode="r")
        except Exception as exc:
            raise self._fail("unreadable video", exc) from None
        if not container.streams.video:
            container.close()
            raise self._fail("the file holds no video stream")
        return container

    def _probe(self) -> None:
        container = self._open()
        try:
            stream = container.streams.video[0]
            self.size = (int(stream.codec_context.width), int(stream.codec_context.height))
            rate = stream.average_rate or stream.guessed_rate or stream.base_rate
            self.fps = float(rate) if rate else None
            if self._expected is not None and self.size != self._expected:
                raise self._fail(
                    f"video is {self.size[0]}x{self.size[1]} but the camera is "
                    f"{self._expected[0]}x{self._expected[1]} (width x height)"
                )
            n = int(stream.frames or 0)
            try:
                frames = container.decode(stream)
                first = next(frames, None)
                if first is None:
                    raise self._fail("unreadable video: no frame could be decoded")
                self._to_float(first)  # pixel format must be convertible
                self._first_time = first.time
                if n <= 0:  # the container does not say: count by decoding
                    n = 1 + sum(1 for _ in frames)
            except FrameError:
                raise
            except Exception as exc:
                raise self._fail("unreadable video", exc) from None
            self.n_frames = n
        finally:
            container.close()

    # -- decoding --------------------------------------------------------------------
    def _to_float(self, frame, colour: bool = False) -> np.ndarray:
        bits = max((c.bits for c in frame.format.components), default=8)
        if colour and len(frame.format.components) >= 3:
            if bits > 8:
                return to_float_image(frame.to_ndarray(format="rgb48le"), max_value=65535.0, colour=True)
            return to_float_image(frame.to_ndarray(format="rgb24"), max_value=255.0, colour=True)
        if bits > 8:
            a = frame.to_ndarray(format="gray16le")
            return to_luminance(a, max_value=65535.0)
        return to_luminance(frame.to_ndarray(format="gray"), max_value=255.0)

    def _index_of(self, frame) -> int | None:
        t = frame.time
        if t is None or self.fps is None or self._first_time is None:
            return None
        return int(round((t - self._first_time) * self.fps))

    def _restart(self) -> None:
        self.close()
        self._container = self._open()
        stream = self._container.streams.video[0]
        self._iter = self._container.decode(stream)
        self._next = 0

    def _seek(self, k: int) -> None:
        """Position the decoder so that frame ``k`` is reached by decoding forwards.

        Seeks to the key frame at or before ``k`` when the time stamps allow it, else
        decodes from the start (going backwards) or on from here (going forwards).
        """
        stream = self._container.streams.video[0]
        if not self._regular or self._first_time is None or not self.fps or stream.time_base is None:
            if k < self._next:
                self._restart()
            return
        target = self._first_time + k / self.fps
        try:
            self._container.seek(
                int(target / stream.time_base), stream=stream, backward=True, any_frame=False
            )
            self._iter = self._container.decode(stream)
            frame = next(self._iter, None)
        except Exception:
            frame = None
        idx = None if frame is None else self._index_of(frame)
        if idx is None or not 0 <= idx <= k:
            self._restart()
            return
        self._pending = frame
        self._next = idx

    def _decode_next(self):
        frame, self._pending = self._pending, None
        return frame if frame is not None else next(self._iter)

    def read(self, k: int, colour: bool = False) -> np.ndarray:
        """Frame ``k`` as float32 ``(H, W)`` in ``[0, 1]`` (``(3, H, W)`` RGB with ``colour`` for a colour video).

        Raises:
            IndexError: ``k`` outside ``[0, n_frames)``.
            FrameError: the frame cannot be decoded.
        """
        k = int(k)
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} outside 0..{self.n_frames - 1} of {self.path}")
        try:
            if self._container is None:
                self._restart()
            if k < self._next or k - self._next > self.SEEK_AHEAD:
                self._seek(k)
            while True:
                try:
                    frame = self._decode_next()
                except StopIteration:
                    raise self._fail(
                        f"frame {k} cannot be decoded: the video ends after {self._next} frames"
                    ) from None
                idx = self._next
                stamp = self._index_of(frame)
                if stamp is not None and stamp != idx:
                    self._regular = False  # irregular time stamps: count frames, never seek
                self._next = idx + 1
                if idx == k:
                    img = self._to_float(frame, colour)
                    break
        except (FrameError, IndexError, MemoryError):
            raise
        except Exception as exc:
            self.close()
            raise self._fail(f"frame {k} cannot be decoded", exc) from None
        if img.shape[-2:] != (self.size[1], self.size[0]):
            raise self._fail(
                f"frame {k} is {img.shape[1]}x{img.shape[0]}, expected {self.size[0]}x{self.size[1]}"
            )
        return img

    def close(self) -> None:
        """Close the container (it reopens on the next read)."""
        if self._container is not None:
            try:
                self._container.close()
            except Exception:
                pass
        self._container = None
        self._iter = None
        self._pending = None
        self._next = 0

    def __getstate__(self):  # picklable: the open container stays behind
        state = self.__dict__.copy()
        state.update(_container=None, _iter=None, _pending=None, _next=0)
        return state

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"VideoReader({str(self.path)!r}, n_frames={self.n_frames}, size={self.size})"
