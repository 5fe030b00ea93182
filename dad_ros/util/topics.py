"""Topic names as image_transport and camera drivers lay them out (ROS-free).

A camera publishes `<base>` (raw Image), `<base>/compressed`, `<base>/compressedDepth` and,
beside the image, `<namespace>/camera_info`. The node takes the base name (relative by default,
so it resolves under the node's namespace) and a transport, and subscribes what image_transport
would; a topic already ending in a transport suffix is taken as it is.
"""

from __future__ import annotations

#: Transport suffixes image_transport appends to the base topic.
TRANSPORT_SUFFIXES = ('compressed', 'compressedDepth', 'theora', 'zstd')


def strip_transport(topic: str) -> str:
    """`topic` without a trailing transport suffix (`rgb/image/compressed` -> `rgb/image`)."""
    topic = topic.rstrip('/') or topic
    for suffix in TRANSPORT_SUFFIXES:
        if topic.endswith('/' + suffix):
            return topic[:-len(suffix) - 1]
    return topic


def transport_of(topic: str) -> str:
    """The transport suffix `topic` ends in, or 'raw'."""
    tail = topic.rstrip('/').rsplit('/', 1)[-1]
    return tail if tail in TRANSPORT_SUFFIXES and '/' in topic.rstrip('/') else 'raw'


def subscription_topic(topic: str, transport: str) -> str:
    """What to subscribe for `topic` with `transport` (raw, compressed, compressedDepth, auto).

    auto: the topic as given. raw: the base topic. Otherwise `<base>/<transport>`, the name an
    image_transport publisher uses, so `rgb/image` + compressed -> `rgb/image/compressed`.
    """
    if transport == 'auto':
        return topic
    base = strip_transport(topic)
    return base if transport == 'raw' else f'{base}/{transport}'


def camera_info_topic(image_topic: str) -> str:
    """The CameraInfo topic beside an image topic, relative when the image topic is.

    `/camera/color/image_raw` -> `/camera/color/camera_info`, `rgb/image` -> `rgb/camera_info`,
    `image` -> `camera_info`, `~/image` -> `~/camera_info`.
    """
    base = strip_transport(image_topic)
    namespace, sep, _ = base.rpartition('/')
    if not sep:
        return 'camera_info'
    return f'{namespace}/camera_info' if namespace else '/camera_info'
