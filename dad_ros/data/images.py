"""sensor_msgs Image / CompressedImage <-> numpy, in both directions, without cv_bridge.

Only message *fields* are read or written, so rosbags' dataclasses and rclpy messages go
through the same code. Conventions (REP 118, image_transport):

- colour comes out as uint8 [H, W, 3] RGB;
- depth comes out as float32 [H, W] metres, NaN where there is no measurement
  (16UC1/mono16 are millimetres with 0 = invalid; 32FC1 is metres, NaN/inf/<=0 invalid);
- a message with a `format` field and no `encoding` field is a CompressedImage: jpeg/png in
  image_transport's `"<enc>; jpeg compressed bgr8"` form or bare `jpeg`/`png`, and
  `"<enc>; compressedDepth png"` (12-byte `<iff` header + PNG) for depth.
"""

from __future__ import annotations

import array
import os
import struct
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, TypeAlias, TypedDict, TypeVar, cast

import numpy as np
import numpy.typing as npt

from dad_ros import defaults
from dad_ros.errors import ImageFormatError

if TYPE_CHECKING:
    from typing_extensions import TypeIs

#: encoding -> (little-endian numpy dtype, channels)
ENCODINGS: dict[str, tuple[str, int]] = {
    'rgb8': ('<u1', 3),
    'bgr8': ('<u1', 3),
    'rgba8': ('<u1', 4),
    'bgra8': ('<u1', 4),
    'mono8': ('<u1', 1),
    'mono16': ('<u2', 1),
    '8UC1': ('<u1', 1),
    '8UC3': ('<u1', 3),
    '16UC1': ('<u2', 1),
    '32FC1': ('<f4', 1),
}
COLOR_ENCODINGS = ('rgb8', 'bgr8', 'rgba8', 'bgra8', 'mono8', 'mono16', '8UC1', '8UC3')
DEPTH_ENCODINGS = ('16UC1', '32FC1', 'mono16')

#: compressedDepth header: int32 format (0 = inverse depth), float32 quantisation A, B.
DEPTH_HEADER = struct.Struct('<iff')
#: image_transport compressedDepth defaults.
DEPTH_MAX = 10.0
DEPTH_QUANTIZATION = 100.0
#: Largest depth a 16-bit millimetre image can hold.
MAX_MM_DEPTH = 65.535
#: Metres per unit of a 16-bit depth image (millimetres; see `dad_ros.defaults`).
MM_DEPTH_SCALE = defaults.MM_DEPTH_SCALE



class ImageFields(TypedDict):
    """sensor_msgs/Image fields without the header, as `image_fields` makes them."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: npt.NDArray[np.uint8]


class CompressedFields(TypedDict):
    """sensor_msgs/CompressedImage fields without the header (`compressed*_fields`)."""

    format: str
    data: npt.NDArray[np.uint8]


#: Either kind of field dict the `*_fields` functions return.
Fields = ImageFields | CompressedFields


class ImageMessage(Protocol):
    """The sensor_msgs/Image fields read here (rclpy and rosbags messages both have them)."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int

    @property
    def data(self) -> object:
        """Numpy array, bytes, array.array or list of ints."""
        ...


class CompressedImageMessage(Protocol):
    """The sensor_msgs/CompressedImage fields read here."""

    format: str

    @property
    def data(self) -> object:
        """Numpy array, bytes, array.array or list of ints."""
        ...

#: The message class `fill_image` / `fill_compressed` fill in and hand back (rclpy's or rosbags').
M = TypeVar('M')

#: uint8 [H, W, 3] RGB.
Rgb: TypeAlias = npt.NDArray[np.uint8]
#: float32 [H, W] metres, NaN invalid.
Depth: TypeAlias = npt.NDArray[np.float32]
#: Pixels in an encoding's own layout: one of the ENCODINGS dtypes (uint8, uint16, float32).
Pixels: TypeAlias = npt.NDArray[np.uint8 | np.uint16 | np.float32]
#: An image file's array as read, before its dtype is checked (a .npy file may hold any).
Loaded: TypeAlias = 'npt.NDArray[np.generic[object]]'


class ImageFactory(Protocol):
    """A message class `rgb_to_image` / `depth_to_image` build from keyword fields."""

    def __call__(self, *, header: object, height: int, width: int, encoding: str,  # noqa: D102
                 is_bigendian: int, step: int, data: npt.NDArray[np.uint8]) -> object: ...


#: What the decoders accept: either message, told apart by `is_compressed`.
AnyImageMessage = ImageMessage | CompressedImageMessage


def _where(topic: str | None) -> str:
    return f' on topic {topic}' if topic else ''


def _canonical(encoding: str) -> str | None:
    if encoding in ENCODINGS:
        return encoding
    upper = encoding.upper()  # '16uc1' and friends
    if upper in ENCODINGS:
        return upper
    lower = encoding.lower()
    if lower in ENCODINGS:
        return lower
    return None


def _buffer(data: object) -> npt.NDArray[np.uint8]:
    """View as flat uint8 the a message's data field (numpy, bytes, array.array or list)."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype != np.uint8 else data.reshape(-1)
    try:  # any buffer; numpy raises TypeError for the rest (lists)
        return np.frombuffer(cast(bytes, data), dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def is_compressed(msg: AnyImageMessage) -> TypeIs[CompressedImageMessage]:
    """Whether a message is a CompressedImage (decided by its fields, not its class)."""
    return hasattr(msg, 'format') and not hasattr(msg, 'encoding')


def image_to_array(msg: ImageMessage, topic: str | None = None) -> Pixels:
    """Pixels of a sensor_msgs/Image in its own encoding's layout, native byte order.

    Row padding (`step`) and `is_bigendian` are honoured; the result is a fresh contiguous array
    ([H, W] for one channel, [H, W, C] otherwise) that does not alias the message buffer.

    Raises:
        ImageFormatError: unsupported encoding, or sizes that disagree with the data length.

    """
    raw_encoding = str(msg.encoding)
    encoding = _canonical(raw_encoding)
    if encoding is None:
        msg_ = (f'unsupported image encoding {raw_encoding!r}{_where(topic)} '
                f'(supported: {", ".join(ENCODINGS)})')
        raise ImageFormatError(msg_)
    dtype_str, channels = ENCODINGS[encoding]
    dtype = np.dtype(dtype_str)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    buf = _buffer(msg.data)
    row_bytes = width * channels * dtype.itemsize
    shape = f'{width}x{height} {raw_encoding} (step {step}, {buf.size} data bytes){_where(topic)}'
    if height <= 0 or width <= 0:
        raise ImageFormatError(f'empty image: {shape}')
    if step < row_bytes:
        msg_ = f'image step {step} is shorter than a row of {row_bytes} bytes: {shape}'
        raise ImageFormatError(msg_)
    if buf.size != step * height:
        msg_ = f'image data has {buf.size} bytes, expected step*height = {step * height}: {shape}'
        raise ImageFormatError(msg_)
    rows = buf.reshape(height, step)[:, :row_bytes]
    if bool(msg.is_bigendian) and dtype.itemsize > 1:
        dtype = dtype.newbyteorder('>')
    pixels = np.ascontiguousarray(rows).view(dtype).astype(dtype.newbyteorder('='), copy=True)
    if channels == 1:
        return pixels.reshape(height, width)
    return pixels.reshape(height, width, channels)


def _parse_format(fmt: str) -> tuple[str, str, bool]:
    """(original encoding or '', codec, is compressedDepth) from a CompressedImage format."""
    text = fmt.strip()
    original = text.split(';', 1)[0].strip() if ';' in text else ''
    lower = text.lower()
    depth = 'compresseddepth' in lower
    if 'rvl' in lower:
        codec = 'rvl'
    elif 'png' in lower:
        codec = 'png'
    elif 'jpeg' in lower or 'jpg' in lower:
        codec = 'jpeg'
    else:  # image_transport treats an empty or unknown format as its default codec
        codec = 'png' if depth else 'jpeg'
    return original, codec, depth


def _imdecode(payload: npt.NDArray[np.uint8], what: str) -> Pixels:
    import cv2

    if payload.size == 0:
        raise ImageFormatError(f'empty compressed payload: {what}')
    image = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageFormatError(f'could not decode compressed image: {what}')
    return cast(Pixels, image)  # PNG and JPEG decode to uint8 or uint16


def _gray_to_rgb(gray: Pixels) -> Rgb:
    if gray.dtype == np.uint16:
        gray = np.right_shift(gray, 8).astype(np.uint8)
    return np.repeat(gray[:, :, None], 3, axis=2)


def image_to_rgb(msg: AnyImageMessage, topic: str | None = None) -> Rgb:
    """uint8 [H, W, 3] RGB from an Image or CompressedImage message.

    Raises:
        ImageFormatError: a depth encoding, an unsupported encoding, or undecodable data.

    """
    if is_compressed(msg):
        fmt = str(msg.format)
        original, codec, depth = _parse_format(fmt)
        what = f'format {fmt!r}{_where(topic)}'
        if depth:
            raise ImageFormatError(f'expected a colour image, got compressedDepth: {what}')
        image = _imdecode(_buffer(msg.data), what)
        if image.ndim == 2:
            return _gray_to_rgb(image)
        if image.dtype == np.uint16:
            image = np.right_shift(image, 8).astype(np.uint8)
        # OpenCV decodes to BGR(A); image_transport encodes colour as bgr8 whatever the source.
        return np.ascontiguousarray(image[:, :, 2::-1])
    pixels = image_to_array(msg, topic)
    encoding = _canonical(str(msg.encoding))
    if encoding == 'rgb8':
        return cast(Rgb, pixels)  # rgb8 pixels are uint8
    if encoding in ('bgr8', '8UC3'):
        return np.ascontiguousarray(pixels[:, :, ::-1])
    if encoding == 'rgba8':
        return np.ascontiguousarray(pixels[:, :, :3])
    if encoding == 'bgra8':
        return np.ascontiguousarray(pixels[:, :, 2::-1])
    if encoding in ('mono8', '8UC1', 'mono16'):
        return _gray_to_rgb(pixels)
    msg_ = (f'expected a colour image, got depth encoding {msg.encoding!r} '
            f'({msg.width}x{msg.height}){_where(topic)}')
    raise ImageFormatError(msg_)


def check_rgb(image: object) -> None:
    """Refuse anything but a non-empty uint8 [H, W, 3] numpy array (every RGB consumer).

    Raises:
        ImageFormatError: another type, dtype or shape (the message says which).

    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        got = getattr(image, 'dtype', type(image).__name__)
        msg = f'RGB image must be a uint8 numpy array, got {got}'
        raise ImageFormatError(msg)
    if image.ndim != 3 or image.shape[2] != 3 or 0 in image.shape:
        msg = f'RGB image must have shape [H, W, 3], got {list(image.shape)}'
        raise ImageFormatError(msg)


def metric_depth(depth: npt.ArrayLike, depth_scale: float = MM_DEPTH_SCALE) -> Depth:
    """float32 metres, NaN invalid, from a depth image in any common encoding.

    Integer images (16UC1) times `depth_scale` are metres (0.001: millimetres) with 0
    invalid; float images (32FC1) are metres already. NaN, inf, zero and negative values are
    invalid. Integers are divided by the units per metre (1000 for millimetres), which is
    exact for the usual scales where multiplying by a rounded 0.001 is not.

    Raises:
        ImageFormatError: not a one-channel numeric image.

    """
    arr = np.asarray(depth)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2 or arr.dtype.kind not in 'uif':
        raise ImageFormatError(f'depth must be a one-channel image, got {arr.dtype.name} '
                               f'with shape {arr.shape}')
    if arr.dtype.kind in 'ui':
        out = arr.astype(np.float32) / np.float32(1.0 / depth_scale)
        out[arr <= 0] = np.nan
        return out
    out = arr.astype(np.float32, copy=True)
    with np.errstate(invalid='ignore'):
        out[~np.isfinite(out) | (out <= 0)] = np.nan
    return out


def _load_image_file(path: Path, what: str, flags: int | None) -> Loaded:
    """An image file through OpenCV (``flags``; None: unchanged) or a .npy array."""
    import cv2

    if not path.is_file():
        raise ImageFormatError(f'{what} {path} does not exist')
    if path.suffix.lower() == '.npy':
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise ImageFormatError(f'cannot read {what} {path}: {err}') from None
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if flags is None else flags)
    if image is None:
        raise ImageFormatError(f'cannot read {what} {path} (not an image OpenCV reads)')
    return image


def read_rgb_file(path: str | os.PathLike[str]) -> Rgb:
    """uint8 [H, W, 3] RGB from an image file, or an RGB .npy array (grey is repeated).

    Files are decoded as ``cv2.imread`` decodes them by default (colour, EXIF orientation
    applied, 16-bit scaled to 8), which is what WildCross' and Depth Anything V2's own
    loaders see; OpenCV's BGR order is undone. The one RGB file reader of sequences,
    ``dad_ros depth`` and ``dad_ros verify``.

    Raises:
        ImageFormatError: missing or undecodable file, or an array that is not 8-bit RGB.

    """
    import cv2

    path = Path(path)
    image = _load_image_file(path, 'image', cv2.IMREAD_COLOR)
    if path.suffix.lower() != '.npy':
        return cast(Rgb, np.ascontiguousarray(image[:, :, ::-1]))  # IMREAD_COLOR: uint8
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ImageFormatError(f'RGB array {path} must be uint8 HxWx3, got '
                               f'{image.dtype.name} with shape {list(image.shape)}')
    return cast(Rgb, np.ascontiguousarray(image))  # its dtype was checked just above


def read_depth_file(path: str | os.PathLike[str],
                    scale: float = MM_DEPTH_SCALE) -> Depth:
    """float32 [H, W] metres (NaN invalid) from a depth file; see `metric_depth`.

    16-bit integer images times `scale` are metres (0.001: millimetres), 0 invalid; float
    images (TIFF, .npy) are metres with NaN, inf, 0 and negative values invalid.

    Raises:
        ImageFormatError: missing or undecodable file, several channels, or 8-bit pixels.

    """
    path = Path(path)
    image = _load_image_file(path, 'depth image', None)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim != 2:
        raise ImageFormatError(f'depth image {path} has shape {list(image.shape)}, expected '
                               'one channel')
    if image.dtype == np.uint8 or image.dtype.kind not in 'uif':
        raise ImageFormatError(f'depth image {path} is {image.dtype.name}; depth needs 16-bit '
                               'integers (times the depth scale) or float metres')
    return metric_depth(image, scale)


def read_depth_png(path: str | os.PathLike[str]) -> Depth:
    """float32 [H, W] metres (NaN invalid) from a uint16 millimetre PNG file (0 = invalid).

    The strict form of `read_depth_file` for folders that hold millimetre PNGs only (WildCross
    `depth/`, `dad_ros embed --depth`).

    Raises:
        ImageFormatError: the file is missing, undecodable, or not 16-bit one-channel.

    """
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageFormatError(f'cannot read depth image {path}')
    if image.dtype != np.uint16 or image.ndim != 2:
        raise ImageFormatError(f'depth image {path} must be uint16 one-channel (millimetres), '
                               f'got {image.dtype.name} with shape {list(image.shape)}')
    return metric_depth(image)


def image_to_depth(msg: AnyImageMessage, topic: str | None = None) -> Depth:
    """float32 [H, W] metres, NaN invalid, from a depth Image or compressed depth message.

    Raises:
        ImageFormatError: a colour encoding, an unsupported encoding, or undecodable data.

    """
    if is_compressed(msg):
        return _compressed_to_depth(msg, topic)
    encoding = _canonical(str(msg.encoding))
    pixels = image_to_array(msg, topic)
    if encoding in ('16UC1', 'mono16'):
        return metric_depth(pixels)
    if encoding == '32FC1':
        return metric_depth(pixels)
    msg_ = (f'expected a depth image (16UC1 mm or 32FC1 m), got {msg.encoding!r} '
            f'({msg.width}x{msg.height}){_where(topic)}')
    raise ImageFormatError(msg_)


def _compressed_to_depth(msg: CompressedImageMessage, topic: str | None) -> Depth:
    fmt = str(msg.format)
    original, codec, depth = _parse_format(fmt)
    what = f'format {fmt!r}{_where(topic)}'
    buf = _buffer(msg.data)
    if not depth:
        image = _imdecode(buf, what)
        if image.ndim != 2 or image.dtype != np.uint16:
            raise ImageFormatError(f'compressed depth must be a 16-bit one-channel PNG: {what}')
        return metric_depth(image)
    if codec == 'rvl':
        raise ImageFormatError(f'compressedDepth rvl is not supported, use png: {what}')
    if buf.size < DEPTH_HEADER.size:
        msg_ = f'compressedDepth data of {buf.size} bytes is shorter than its header: {what}'
        raise ImageFormatError(msg_)
    _, quant_a, quant_b = DEPTH_HEADER.unpack(buf[:DEPTH_HEADER.size].tobytes())
    image = _imdecode(buf[DEPTH_HEADER.size:], what)
    if image.ndim != 2 or image.dtype != np.uint16:
        raise ImageFormatError(f'compressedDepth payload is not a 16-bit one-channel PNG: {what}')
    encoding = _canonical(original) if original else '16UC1'
    if encoding in ('16UC1', 'mono16'):
        return metric_depth(image)
    if encoding == '32FC1':
        q = image.astype(np.float32)
        with np.errstate(divide='ignore', invalid='ignore'):
            metres = np.float32(quant_a) / (q - np.float32(quant_b))
        metres[image == 0] = np.nan
        return metric_depth(metres)
    raise ImageFormatError(f'compressedDepth of unsupported encoding {original!r}: {what}')


# ----------------------------------------------------------------------------- numpy -> message


def _check_array(array_: Pixels, encoding: str
                 ) -> tuple[np.dtype[np.uint8 | np.uint16 | np.float32], int]:
    dtype_str, channels = ENCODINGS[encoding]
    dtype = np.dtype(dtype_str).newbyteorder('=')
    expected = (2,) if channels == 1 else (3,)
    if array_.ndim not in expected or (channels > 1 and array_.shape[2] != channels):
        shape = 'HxW' if channels == 1 else f'HxWx{channels}'
        msg = f'{encoding} needs a {shape} array, got shape {array_.shape}'
        raise ImageFormatError(msg)
    if array_.dtype != dtype:
        msg = f'{encoding} needs dtype {dtype.name}, got {array_.dtype.name}'
        raise ImageFormatError(msg)
    return dtype, channels


def image_fields(pixels: Pixels, encoding: str, *, big_endian: bool | None = None,
                 step: int | None = None) -> ImageFields:
    """sensor_msgs/Image fields (no header) for pixels already in `encoding`'s layout.

    Args:
        pixels: [H, W] or [H, W, C] array with the encoding's dtype.
        encoding: one of ENCODINGS.
        big_endian: byte order of `data` (default: this machine's, as cv_bridge does).
        step: row length in bytes, >= W*C*itemsize; extra bytes are zero padding.

    Returns:
        height, width, encoding, is_bigendian, step, data (uint8 numpy array).

    """
    canonical = _canonical(encoding)
    if canonical is None:
        raise ImageFormatError(f'unsupported image encoding {encoding!r}')
    dtype, channels = _check_array(pixels, canonical)
    height, width = pixels.shape[:2]
    if big_endian is None:
        big_endian = sys.byteorder == 'big'
    ordered = pixels.astype(dtype.newbyteorder('>' if big_endian else '<'), copy=False)
    rows = np.ascontiguousarray(ordered).view(np.uint8).reshape(height, -1)
    row_bytes = rows.shape[1]
    if step is None:
        step = row_bytes
    if step < row_bytes:
        raise ImageFormatError(f'step {step} is shorter than a {row_bytes}-byte row')
    if step > row_bytes:
        padded = np.zeros((height, step), dtype=np.uint8)
        padded[:, :row_bytes] = rows
        rows = padded
    return {
        'height': int(height),
        'width': int(width),
        'encoding': canonical,
        'is_bigendian': int(bool(big_endian)),
        'step': int(step),
        'data': rows.reshape(-1),
    }


def rgb_to_pixels(rgb: Rgb, encoding: str = 'rgb8') -> Pixels:
    """Convert uint8 [H, W, 3] RGB to the pixel layout of a colour encoding."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        msg = f'RGB input must be a uint8 HxWx3 array, got {rgb.dtype.name} {rgb.shape}'
        raise ImageFormatError(msg)
    canonical = _canonical(encoding)
    if canonical == 'rgb8':
        return rgb
    if canonical in ('bgr8', '8UC3'):
        return np.ascontiguousarray(rgb[:, :, ::-1])
    alpha = np.full(rgb.shape[:2] + (1,), 255, dtype=np.uint8)
    if canonical == 'rgba8':
        return np.concatenate([rgb, alpha], axis=2)
    if canonical == 'bgra8':
        return np.concatenate([rgb[:, :, ::-1], alpha], axis=2)
    if canonical in ('mono8', '8UC1', 'mono16'):
        import cv2

        gray = cast(Rgb, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY))
        return gray.astype(np.uint16) * 257 if canonical == 'mono16' else gray
    raise ImageFormatError(f'{encoding!r} is not a colour encoding ({", ".join(COLOR_ENCODINGS)})')


def metres_to_mm(depth: npt.ArrayLike) -> npt.NDArray[np.uint16]:
    """uint16 millimetres from float metres: NaN, <= 0 and beyond 65.535 m become 0 (invalid)."""
    depth = np.asarray(depth, dtype=np.float32)
    with np.errstate(invalid='ignore'):
        valid = np.isfinite(depth) & (depth > 0) & (depth <= MAX_MM_DEPTH)
    mm = np.zeros(depth.shape, dtype=np.uint16)
    mm[valid] = np.rint(depth[valid] * 1000.0).astype(np.uint16)
    return mm


def depth_to_pixels(depth: Depth, encoding: str = '32FC1') -> Pixels:
    """Convert float32 metres (NaN invalid) to the pixel layout of a depth encoding."""
    if depth.ndim != 2:
        raise ImageFormatError(f'depth input must be an HxW array, got shape {depth.shape}')
    canonical = _canonical(encoding)
    if canonical == '32FC1':
        return metric_depth(np.asarray(depth, dtype=np.float32))  # metres in, metres out
    if canonical in ('16UC1', 'mono16'):
        return metres_to_mm(depth)
    raise ImageFormatError(f'{encoding!r} is not a depth encoding ({", ".join(DEPTH_ENCODINGS)})')


def _finish(fields: ImageFields, factory: ImageFactory | None,
            header: object) -> object:
    if factory is None:
        if header is not None:
            return {**fields, 'header': header}
        return fields
    return factory(header=header, **fields)


def rgb_to_image(rgb: Rgb, encoding: str = 'rgb8', *,
                 factory: ImageFactory | None = None, header: object = None,
                 big_endian: bool | None = None, step: int | None = None) -> object:
    """Build an Image message (via `factory`, e.g. a rosbags class) or field dict from RGB."""
    fields = image_fields(rgb_to_pixels(rgb, encoding), encoding, big_endian=big_endian,
                          step=step)
    return _finish(fields, factory, header)


def depth_to_image(depth: Depth, encoding: str = '32FC1', *,
                   factory: ImageFactory | None = None, header: object = None,
                   big_endian: bool | None = None, step: int | None = None) -> object:
    """Build an Image message (via `factory`) or field dict from metres, NaN invalid."""
    fields = image_fields(depth_to_pixels(depth, encoding), encoding, big_endian=big_endian,
                          step=step)
    return _finish(fields, factory, header)


def compressed_fields(rgb: Rgb, codec: str = 'jpeg', *, quality: int = 90,
                      encoding: str = 'rgb8') -> CompressedFields:
    """CompressedImage fields (format, data) the way image_transport's `compressed` writes them.

    Colour is encoded as bgr8 (OpenCV order) whatever `encoding` names; the format string
    records the original encoding so subscribers know to convert back.
    """
    import cv2

    codec = codec.lower()
    if codec not in ('jpeg', 'png'):
        raise ImageFormatError(f'unsupported compression codec {codec!r} (jpeg, png)')
    image: Pixels
    if rgb.ndim == 2 and rgb.dtype == np.uint8:
        image, pixfmt, encoding = rgb, 'mono8', 'mono8'
    else:
        image, pixfmt = rgb_to_pixels(rgb, 'bgr8'), 'bgr8'
    if codec == 'jpeg':
        ok, payload = cv2.imencode('.jpg', image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    else:
        ok, payload = cv2.imencode('.png', image)
    if not ok:
        raise ImageFormatError(f'OpenCV could not encode a {image.shape} image as {codec}')
    return {'format': f'{encoding}; {codec} compressed {pixfmt}', 'data': payload.reshape(-1)}


def compressed_depth_fields(depth: Depth, encoding: str = '16UC1', *,
                            depth_max: float = DEPTH_MAX,
                            quantization: float = DEPTH_QUANTIZATION,
                            png_level: int = 3) -> CompressedFields:
    """CompressedImage fields in image_transport's `compressedDepth png` form.

    16UC1 stores millimetres (depths beyond `depth_max` are dropped, as the publisher does);
    32FC1 stores inverse depth q = A/d + B with A = z0(z0+1), B = 1 - A/depth_max, q = 0 for
    invalid or out-of-range depth. q is clipped to 65535 (very close depths).
    """
    import cv2

    canonical = _canonical(encoding)
    if depth.ndim != 2:
        raise ImageFormatError(f'depth input must be an HxW array, got shape {depth.shape}')
    depth = metric_depth(np.asarray(depth, dtype=np.float32))  # metres, NaN invalid
    if canonical in ('16UC1', 'mono16'):
        mm = metres_to_mm(depth)
        mm[mm > depth_max * 1000.0] = 0
        image, quant_a, quant_b = mm, 0.0, 0.0
    elif canonical == '32FC1':
        quant_a = quantization * (quantization + 1.0)
        quant_b = 1.0 - quant_a / depth_max
        with np.errstate(invalid='ignore', divide='ignore'):
            valid = np.isfinite(depth) & (depth < depth_max)
            q = np.where(valid, quant_a / depth + quant_b, 0.0)
        image = np.clip(q, 0, 65535).astype(np.uint16)
    else:
        raise ImageFormatError(f'compressedDepth needs 16UC1 or 32FC1, got {encoding!r}')
    ok, payload = cv2.imencode('.png', image, [cv2.IMWRITE_PNG_COMPRESSION, int(png_level)])
    if not ok:
        raise ImageFormatError(f'OpenCV could not encode a {image.shape} depth PNG')
    header = DEPTH_HEADER.pack(0, quant_a, quant_b)
    data = np.concatenate([np.frombuffer(header, dtype=np.uint8), payload.reshape(-1)])
    return {'format': f'{canonical}; compressedDepth png', 'data': data}


def _set_data(msg: object, data: npt.NDArray[np.uint8]) -> None:
    value: object
    if isinstance(getattr(msg, 'data', None), np.ndarray):
        value = np.ascontiguousarray(data, dtype=np.uint8)
    else:  # rclpy messages keep uint8[] as array.array('B'); bytes go in without a slow check
        value = array.array('B', np.ascontiguousarray(data, dtype=np.uint8).tobytes())
    setattr(msg, 'data', value)  # noqa: B010 (any message class; rclpy's have no types)


def fill_image(msg: M, pixels: Pixels, encoding: str, *, big_endian: bool | None = None,
               step: int | None = None) -> M:
    """Set the image fields of any Image-like message object in place and return it.

    `pixels` is in the encoding's layout (see image_fields); the header is left alone. Works for
    rclpy messages (data becomes array.array('B')) and rosbags dataclasses (numpy data).
    """
    fields = image_fields(pixels, encoding, big_endian=big_endian, step=step)
    for name in ('height', 'width', 'encoding', 'is_bigendian', 'step'):
        setattr(msg, name, fields[name])
    _set_data(msg, fields['data'])
    return msg


def fill_compressed(msg: M, fields: CompressedFields) -> M:
    """Set `format` and `data` of any CompressedImage-like message from *_fields output."""
    setattr(msg, 'format', fields['format'])  # noqa: B010 (as in _set_data)
    _set_data(msg, fields['data'])
    return msg
