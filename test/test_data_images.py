"""Image message <-> numpy conversion: every encoding, padding, byte order, compression."""

from __future__ import annotations

import array
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dad_ros.data import images
from dad_ros.data.bagwrite import typestore
from dad_ros.errors import ImageFormatError

COLOR = ['rgb8', 'bgr8', 'rgba8', 'bgra8']
sizes = st.tuples(st.integers(1, 9), st.integers(1, 9))


def msg_from(fields: dict) -> SimpleNamespace:
    return SimpleNamespace(**fields)


@settings(max_examples=30, deadline=None)
@given(data=st.data(), encoding=st.sampled_from(COLOR), pad=st.integers(0, 7),
       big=st.booleans())
def test_colour_round_trip(data, encoding: str, pad: int, big: bool) -> None:
    h, w = data.draw(sizes)
    rgb = data.draw(arrays(np.uint8, (h, w, 3)))
    channels = 4 if 'a' in encoding else 3
    fields = images.rgb_to_image(rgb, encoding, step=w * channels + pad, big_endian=big)
    assert fields['step'] == w * channels + pad
    assert len(fields['data']) == fields['step'] * h
    np.testing.assert_array_equal(images.image_to_rgb(msg_from(fields)), rgb)


@settings(max_examples=30, deadline=None)
@given(data=st.data(), encoding=st.sampled_from(['mono16', '16UC1']), pad=st.integers(0, 3),
       big=st.booleans())
def test_uint16_round_trip_honours_byte_order_and_padding(data, encoding, pad, big) -> None:
    h, w = data.draw(sizes)
    pixels = data.draw(arrays(np.uint16, (h, w)))
    fields = images.image_fields(pixels, encoding, big_endian=big, step=2 * w + 2 * pad)
    msg = msg_from(fields)
    assert msg.is_bigendian == int(big)
    np.testing.assert_array_equal(images.image_to_array(msg), pixels)


def test_big_endian_bytes_are_really_swapped() -> None:
    pixels = np.array([[0x0102]], dtype=np.uint16)
    big = images.image_fields(pixels, '16UC1', big_endian=True)
    little = images.image_fields(pixels, '16UC1', big_endian=False)
    assert big['data'].tolist() == [1, 2]
    assert little['data'].tolist() == [2, 1]
    assert images.image_to_array(msg_from(big))[0, 0] == 0x0102


@settings(max_examples=30, deadline=None)
@given(data=st.data(), pad=st.integers(0, 5), big=st.booleans())
def test_32fc1_depth_round_trip(data, pad: int, big: bool) -> None:
    h, w = data.draw(sizes)
    depth = data.draw(arrays(np.float32, (h, w), elements=st.one_of(
        st.floats(0.015625, 200.0, width=32), st.just(float('nan')))))
    fields = images.depth_to_image(depth, '32FC1', step=4 * w + pad, big_endian=big)
    out = images.image_to_depth(msg_from(fields))
    np.testing.assert_array_equal(np.isnan(out), np.isnan(depth))
    np.testing.assert_array_equal(out[~np.isnan(out)], depth[~np.isnan(depth)])


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_16uc1_depth_round_trip_to_the_millimetre(data) -> None:
    h, w = data.draw(sizes)
    depth = data.draw(arrays(np.float32, (h, w), elements=st.one_of(
        st.floats(0.0009765625, 65.0, width=32), st.just(float('nan')))))
    out = images.image_to_depth(msg_from(images.depth_to_image(depth, '16UC1')))
    valid = ~np.isnan(depth)
    np.testing.assert_array_equal(np.isnan(out), ~valid)
    assert np.all(np.abs(out[valid] - depth[valid]) <= 0.0005 + 1e-6)


def test_depth_invalid_values() -> None:
    mm = np.array([[0, 1500]], dtype=np.uint16)
    depth = images.image_to_depth(msg_from(images.image_fields(mm, '16UC1')))
    assert np.isnan(depth[0, 0]) and depth[0, 1] == pytest.approx(1.5)
    metres = np.array([[np.inf, -1.0, 0.0, 2.5]], dtype=np.float32)
    depth = images.image_to_depth(msg_from(images.image_fields(metres, '32FC1')))
    assert np.isnan(depth[0, :3]).all() and depth[0, 3] == 2.5
    assert images.metres_to_mm(np.array([70.0, np.nan, 1.0])).tolist() == [0, 0, 1000]


def test_mono_encodings_become_grey_rgb() -> None:
    grey = np.array([[0, 128, 255]], dtype=np.uint8)
    rgb = images.image_to_rgb(msg_from(images.image_fields(grey, 'mono8')))
    assert rgb.shape == (1, 3, 3) and (rgb[..., 0] == grey).all() and (rgb[..., 2] == grey).all()
    grey16 = grey.astype(np.uint16) * 257
    rgb16 = images.image_to_rgb(msg_from(images.image_fields(grey16, 'mono16')))
    np.testing.assert_array_equal(rgb16[..., 1], grey)


def test_rosbags_and_rclpy_style_messages() -> None:
    store = typestore()
    image_cls = store.types['sensor_msgs/msg/Image']
    header = store.types['std_msgs/msg/Header'](
        stamp=store.types['builtin_interfaces/msg/Time'](sec=1, nanosec=2), frame_id='cam')
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = images.rgb_to_image(rgb, 'bgr8', factory=image_cls, header=header)
    raw = store.serialize_cdr(msg, 'sensor_msgs/msg/Image')
    back = store.deserialize_cdr(raw, 'sensor_msgs/msg/Image')
    np.testing.assert_array_equal(images.image_to_rgb(back), rgb)
    # rclpy keeps uint8[] as array.array('B'); fill_image must keep that type.
    rclpy_like = SimpleNamespace(header=None, height=0, width=0, encoding='', is_bigendian=0,
                                 step=0, data=array.array('B'))
    images.fill_image(rclpy_like, rgb, 'rgb8')
    assert isinstance(rclpy_like.data, array.array) and rclpy_like.step == 9
    np.testing.assert_array_equal(images.image_to_rgb(rclpy_like), rgb)
    as_bytes = SimpleNamespace(**{**vars(rclpy_like), 'data': bytes(rclpy_like.data)})
    np.testing.assert_array_equal(images.image_to_rgb(as_bytes), rgb)


@pytest.mark.parametrize(('fields', 'match'), [
    ({'encoding': 'yuv422'}, "unsupported image encoding 'yuv422' on topic /cam"),
    ({'step': 5}, 'step 5 is shorter than a row of 6 bytes.*2x2 rgb8.*/cam'),
    ({'data': np.zeros(11, np.uint8)}, r'11 bytes, expected step\*height = 12.*/cam'),
    ({'height': 0}, 'empty image'),
])
def test_inconsistent_images_name_the_problem(fields, match) -> None:
    base = images.rgb_to_image(np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(ImageFormatError, match=match):
        images.image_to_rgb(msg_from({**base, **fields}), topic='/cam')


def test_wrong_kind_of_image() -> None:
    depth_msg = msg_from(images.depth_to_image(np.ones((2, 2), np.float32)))
    with pytest.raises(ImageFormatError, match="expected a colour image, got depth encoding "
                                               "'32FC1' .2x2. on topic /rgb"):
        images.image_to_rgb(depth_msg, topic='/rgb')
    with pytest.raises(ImageFormatError, match="expected a depth image.*'rgb8'"):
        images.image_to_depth(msg_from(images.rgb_to_image(np.zeros((2, 2, 3), np.uint8))))
    with pytest.raises(ImageFormatError, match='uint8 HxWx3'):
        images.rgb_to_image(np.zeros((2, 2), np.uint8))


def smooth_rgb(h: int = 24, w: int = 32) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 7 % 256, y * 9 % 256, (x + y) * 3 % 256], axis=2).astype(np.uint8)


@pytest.mark.parametrize('fmt', ['rgb8; png compressed bgr8', 'png', 'bgr8; png compressed bgr8'])
def test_compressed_png_is_lossless_and_rgb_ordered(fmt: str) -> None:
    rgb = smooth_rgb()
    fields = images.compressed_fields(rgb, 'png')
    assert fields['format'] == 'rgb8; png compressed bgr8'
    msg = SimpleNamespace(format=fmt, data=fields['data'])
    assert images.is_compressed(msg)
    np.testing.assert_array_equal(images.image_to_rgb(msg), rgb)


@pytest.mark.parametrize('fmt', ['rgb8; jpeg compressed bgr8', 'jpeg', 'jpg', ''])
def test_compressed_jpeg_is_close(fmt: str) -> None:
    rgb = np.zeros((32, 32, 3), np.uint8)
    rgb[..., 0] = 200  # pure red must stay red: channel order is checked, not only values
    fields = images.compressed_fields(rgb, 'jpeg', quality=95)
    out = images.image_to_rgb(SimpleNamespace(format=fmt, data=fields['data']))
    assert np.abs(out.astype(int) - rgb).max() < 8


def test_compressed_garbage_is_an_error() -> None:
    msg = SimpleNamespace(format='rgb8; jpeg compressed bgr8', data=b'not a jpeg')
    with pytest.raises(ImageFormatError, match='could not decode.*jpeg.*topic /c'):
        images.image_to_rgb(msg, topic='/c')


@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_compressed_depth_16uc1_round_trip(data) -> None:
    h, w = data.draw(sizes)
    depth = data.draw(arrays(np.float32, (h, w), elements=st.one_of(
        st.floats(0.0009765625, 9.875, width=32), st.just(float('nan')))))
    fields = images.compressed_depth_fields(depth, '16UC1')
    assert fields['format'] == '16UC1; compressedDepth png'
    out = images.image_to_depth(SimpleNamespace(**fields))
    valid = ~np.isnan(depth)
    np.testing.assert_array_equal(np.isnan(out), ~valid)
    assert np.all(np.abs(out[valid] - depth[valid]) <= 0.0005 + 1e-6)


@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_compressed_depth_32fc1_quantisation_bound(data) -> None:
    h, w = data.draw(sizes)
    depth = data.draw(arrays(np.float32, (h, w), elements=st.one_of(
        st.floats(0.25, 9.875, width=32), st.just(float('nan')))))
    fields = images.compressed_depth_fields(depth, '32FC1')
    _, a, b = struct.unpack('<iff', bytes(fields['data'][:12]))
    assert a == pytest.approx(100 * 101) and b == pytest.approx(1 - 10100 / 10.0)
    out = images.image_to_depth(SimpleNamespace(**fields))
    valid = ~np.isnan(depth)
    np.testing.assert_array_equal(np.isnan(out), ~valid)
    # one quantisation step of q = A/d + B is d^2/A metres; rounding is within one step
    bound = depth[valid].astype(np.float64) ** 2 / a + 1e-4
    assert np.all(np.abs(out[valid] - depth[valid]) <= bound)


def test_compressed_depth_errors() -> None:
    with pytest.raises(ImageFormatError, match='shorter than its header'):
        images.image_to_depth(SimpleNamespace(format='16UC1; compressedDepth png', data=b'abc'))
    with pytest.raises(ImageFormatError, match='rvl is not supported'):
        images.image_to_depth(SimpleNamespace(format='16UC1; compressedDepth rvl', data=b'x' * 20))
    fields = images.compressed_fields(smooth_rgb(), 'png')
    with pytest.raises(ImageFormatError, match='16-bit one-channel'):
        images.image_to_depth(SimpleNamespace(**fields))
    with pytest.raises(ImageFormatError, match='got compressedDepth'):
        images.image_to_rgb(SimpleNamespace(**images.compressed_depth_fields(np.ones((2, 2)))))


def test_read_depth_png_is_millimetres_with_zero_invalid(tmp_path) -> None:
    import cv2

    from dad_ros.data.images import read_depth_png

    mm = np.array([[0, 1500], [65535, 1]], dtype=np.uint16)
    path = tmp_path / 'd.png'
    assert cv2.imwrite(str(path), mm)
    depth = read_depth_png(path)
    assert depth.dtype == np.float32 and np.isnan(depth[0, 0])
    np.testing.assert_array_equal(depth[~np.isnan(depth)],
                                  np.array([1.5, 65.535, 0.001], dtype=np.float32))
    assert cv2.imwrite(str(tmp_path / 'rgb.png'), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(ImageFormatError, match='uint16 one-channel'):
        read_depth_png(tmp_path / 'rgb.png')
    with pytest.raises(ImageFormatError, match='cannot read depth image'):
        read_depth_png(tmp_path / 'missing.png')


def test_read_depth_file_scales_integers_and_keeps_float_metres(tmp_path) -> None:
    import cv2

    from dad_ros.data.images import read_depth_file

    units = np.array([[0, 1500], [65535, 7]], dtype=np.uint16)
    assert cv2.imwrite(str(tmp_path / 'd.png'), units)
    mm = read_depth_file(tmp_path / 'd.png')
    assert np.isnan(mm[0, 0])
    np.testing.assert_array_equal(mm.ravel()[1:], np.float32([1.5, 65.535, 0.007]))
    # the PNG reader and the general one agree bit for bit on millimetres
    np.testing.assert_array_equal(mm, images.read_depth_png(tmp_path / 'd.png'))
    tenth = read_depth_file(tmp_path / 'd.png', 0.0001)
    np.testing.assert_array_equal(tenth.ravel()[1:], np.float32([0.15, 6.5535, 0.0007]))
    metres = np.array([[np.nan, 2.5], [0.0, -1.0], [np.inf, 3.0]], dtype=np.float32)
    np.save(tmp_path / 'm.npy', metres)
    out = read_depth_file(tmp_path / 'm.npy', 0.001)  # float files are metres: no scaling
    assert np.isnan(out[[0, 1, 1, 2], [0, 0, 1, 0]]).all()
    assert out[0, 1] == 2.5 and out[2, 1] == 3.0
    assert cv2.imwrite(str(tmp_path / 'eight.png'), np.ones((2, 2), np.uint8))
    assert cv2.imwrite(str(tmp_path / 'rgb.png'), np.ones((2, 2, 3), np.uint16))
    (tmp_path / 'junk.png').write_bytes(b'not a png')
    for name, message in (('eight.png', 'is uint8'), ('rgb.png', 'expected one channel'),
                          ('junk.png', 'cannot read depth image'), ('none.png', 'does not exist')):
        with pytest.raises(ImageFormatError, match=message):
            read_depth_file(tmp_path / name)


def test_read_rgb_file_gives_rgb_from_files_and_arrays(tmp_path) -> None:
    import cv2

    from dad_ros.data.images import read_rgb_file

    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[..., 0] = 200  # red
    assert cv2.imwrite(str(tmp_path / 'red.png'), rgb[:, :, ::-1])
    np.testing.assert_array_equal(read_rgb_file(tmp_path / 'red.png'), rgb)
    np.save(tmp_path / 'red.npy', rgb)
    np.testing.assert_array_equal(read_rgb_file(tmp_path / 'red.npy'), rgb)
    np.save(tmp_path / 'grey.npy', rgb[:, :, 0])
    assert read_rgb_file(tmp_path / 'grey.npy').shape == (3, 4, 3)
    np.save(tmp_path / 'float.npy', rgb.astype(np.float32))
    with pytest.raises(ImageFormatError, match='must be uint8 HxWx3'):
        read_rgb_file(tmp_path / 'float.npy')
    with pytest.raises(ImageFormatError, match='does not exist'):
        read_rgb_file(tmp_path / 'none.png')


@pytest.mark.parametrize('bad, message', [
    (np.zeros((2, 2, 3), np.float32), 'uint8 numpy array, got float32'),
    ([[0]], 'uint8 numpy array, got list'),
    (np.zeros((2, 2), np.uint8), r'shape \[H, W, 3\], got \[2, 2\]'),
    (np.zeros((0, 2, 3), np.uint8), r'got \[0, 2, 3\]'),
])
def test_check_rgb_refuses_what_no_consumer_takes(bad, message) -> None:
    from dad_ros.model import Preprocessor

    with pytest.raises(ImageFormatError, match=message):
        images.check_rgb(bad)
    with pytest.raises(ImageFormatError, match=message):  # the encoder's preprocessing too
        Preprocessor(image_size=28).rgb(bad)
