"""Test helpers that make real things: an HTTP server on 127.0.0.1 and videos encoded with PyAV."""

from __future__ import annotations

import functools
import http.server
import threading
from pathlib import Path

import av
import numpy as np


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


class HttpServer:
    """A real HTTP server for a folder, on 127.0.0.1 and a free port, in a thread."""

    def __init__(self, root: Path):
        handler = functools.partial(_Quiet, directory=str(root))
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def moving_texture(n: int, width: int, height: int, speed: float = 4.0, seed: int = 0) -> list[np.ndarray]:
    """Frames of a random smooth texture translating by `speed` px/frame (RGB uint8)."""
    rng = np.random.default_rng(seed)
    big = rng.random((height // 4 + 8, (width + int(speed * n)) // 4 + 8, 3))
    import cv2

    tex = cv2.resize((big * 255).astype(np.uint8), (big.shape[1] * 4, big.shape[0] * 4), interpolation=cv2.INTER_CUBIC)
    return [np.ascontiguousarray(tex[:height, int(i * speed):int(i * speed) + width]) for i in range(n)]


def encode_mp4(path: Path, frames: list[np.ndarray], fps: int = 25, faststart: bool = False) -> Path:
    """H.264 mp4 through PyAV; the index (moov) goes at the end unless faststart."""
    opts = {"movflags": "+faststart"} if faststart else {}
    with av.open(str(path), "w", options=opts) as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height = frames[0].shape[1], frames[0].shape[0]
        s.pix_fmt = "yuv420p"
        s.options = {"preset": "ultrafast", "crf": "20"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path
