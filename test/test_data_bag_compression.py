"""Bags `ros2 bag record --compression-mode file|message` writes (zstd) read like plain ones."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from dad_ros.data import images
from dad_ros.data.bag import read_bag
from dad_ros.data.bagwrite import MessageFactory, typestore


@pytest.mark.parametrize('plugin', [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
@pytest.mark.parametrize('mode', [CompressionMode.FILE, CompressionMode.MESSAGE])
def test_compressed_bags_read(tmp_path, plugin, mode) -> None:
    factory = MessageFactory(typestore())
    writer = Writer(tmp_path / 'bag', version=9, storage_plugin=plugin)
    writer.set_compression(mode, CompressionFormat.ZSTD)
    writer.open()
    conn = writer.add_connection('/rgb', 'sensor_msgs/msg/Image', typestore=factory.store)
    rgb = np.arange(8 * 8 * 3, dtype=np.uint8).reshape(8, 8, 3)
    for i in range(3):
        msg = factory.image(images.image_fields(rgb, 'rgb8'), 100.0 + i, 'camera')
        writer.write(conn, (100 + i) * 10**9,
                     factory.store.serialize_cdr(msg, 'sensor_msgs/msg/Image'))
    writer.close()
    frames = list(read_bag(tmp_path / 'bag', depth_topic='', pose_topic=''))
    assert [f.stamp for f in frames] == [100.0, 101.0, 102.0]
    np.testing.assert_array_equal(frames[0].rgb, rgb)
