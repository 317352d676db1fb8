"""The client side of viser's websocket protocol, for tabs without a browser (the class load and the
protocol checks): connect as a browser does, encode and decode messages with viser's own classes.
It holds the tools' knowledge of viser, so they import viser only through it (docs/design.md)."""

from __future__ import annotations

import functools

HOST = "127.0.0.1"  # every tab without a browser talks to this machine only


def messages():
    """Return viser's message classes (``viser._messages``)."""
    from viser import _messages

    return _messages


def connect(port: int, timeout: float = 30.0):
    """Return a websocket connection to the app on `port`, as the browser opens it (subprotocol
    ``viser-v<version>``): await it, or use it as ``async with``."""
    import viser
    import websockets

    return websockets.connect(f"ws://{HOST}:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                              max_size=None, open_timeout=timeout)


def camera_message(height: int = 720, width: int = 1280):
    """Return the camera message a browser sends first (the server builds the session after it)."""
    return messages().ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.5, 0.5, 20.0), fov=0.05, near=0.01, far=1000.0,
        image_height=height, image_width=width, look_at=(0.5, 0.5, 0.0), up_direction=(0.0, 1.0, 0.0))


def decode(frame: bytes) -> list[dict]:
    """Return the messages of one server frame (zstd-compressed msgpack, then raw buffers)."""
    import msgspec

    n_inner = int.from_bytes(frame[:8], "little")
    n_comp = int.from_bytes(frame[8:16], "little")
    inner = _decompressor().decompress(frame[16:16 + n_comp], max_output_size=n_inner)
    return msgspec.msgpack.decode(inner)["messages"]


@functools.lru_cache(maxsize=1)
def _decompressor():
    """One zstd decompressor a process: making one costs ~47 us, more than decoding a frame, and a
    class's students receive ~1000 frames a second."""
    import zstandard

    return zstandard.ZstdDecompressor()


def encode(message) -> bytes:
    """Return a viser message as the browser sends it: msgpack of its serializable dict."""
    import msgspec

    return msgspec.msgpack.encode(message.as_serializable_dict())
