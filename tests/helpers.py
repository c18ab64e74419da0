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
    return [np.ascontiguousarray(tex[:height, int(i * speed) : int(i * speed) + width]) for i in range(n)]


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


def real_frames_1242x375(video: Path, n: int) -> list[np.ndarray]:
    """n frames of a real driving video, resized and cropped to KITTI's 1242x375 (BGR)."""
    import cv2

    out = []
    with av.open(str(video)) as c:
        for f in c.decode(video=0):
            img = f.to_ndarray(format="bgr24")
            h = int(round(img.shape[0] * 1242 / img.shape[1]))
            img = cv2.resize(img, (1242, h), interpolation=cv2.INTER_AREA)
            y0 = (h - 375) // 2
            out.append(np.ascontiguousarray(img[y0 : y0 + 375]))
            if len(out) == n:
                break
    return out


def build_kitti_tree(root: Path, sample: Path, video: Path) -> Path:
    """KITTI raw layout with the real calib files of the sample and real video frames at 1242x375.

    drive_0001: frames 0..9 (image_02 and image_03); drive_0002: frames 0, 1, 2, 4, 5 (3 is missing).
    """
    import shutil

    import cv2

    (root / "2011_09_26").mkdir(parents=True, exist_ok=True)
    for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        shutil.copy(sample / "2011_09_26" / f, root / "2011_09_26" / f)
    frames = real_frames_1242x375(video, 12)
    for drive, idx in (("2011_09_26_drive_0001_sync", range(10)), ("2011_09_26_drive_0002_sync", [0, 1, 2, 4, 5])):
        for cam in (2, 3):
            d = root / "2011_09_26" / drive / f"image_0{cam}" / "data"
            d.mkdir(parents=True, exist_ok=True)
            for i in idx:
                cv2.imwrite(str(d / f"{i:010d}.png"), frames[i])
    return root


# the smallest real training run the CLI tests use: 192x64, ResNet-18 encoders, no pretrained weights, no loader workers
SMALL_TRAIN = ["--size", "192x64", "--batch-size", "2", "--encoder", "resnet18", "--pose-encoder", "resnet18",
               "--pretrained", "none", "--workers", "0", "--camera", "net"]  # fmt: skip


def dev_stdout_state() -> tuple[bool, str]:
    """Whether /dev/stdout is a symlink, and what it points to (or its mode when it is not one)."""
    import os

    p = "/dev/stdout"
    return (True, os.readlink(p)) if os.path.islink(p) else (False, oct(os.lstat(p).st_mode))


def json_on_every_stdout(
    cmd: list[str], tmp_path: Path, timeout: int = 600, modes: tuple[str, ...] = ("file", "pipe", "devnull")
) -> dict:
    """Run a `--json -` command with its stdout a regular file, a pipe and /dev/null (those of `modes`): rc 0 each time,
    the file and the pipe hold exactly one JSON document (json.loads takes nothing else), the tables are not on stdout,
    and /dev/stdout is what it was. The first document."""
    import json
    import subprocess

    import cli_runner

    before = dev_stdout_state()
    docs = []
    for mode in modes:
        out_file = tmp_path / "stdout.json"
        with open(out_file, "w") as f:
            stdout = {"file": f, "pipe": subprocess.PIPE, "devnull": subprocess.DEVNULL}[mode]
            r = cli_runner.run(cmd, stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=timeout)
        assert r.returncode == 0, (mode, r.stderr[-2000:])
        if mode != "devnull":
            docs.append(json.loads(out_file.read_text() if mode == "file" else r.stdout))
        assert dev_stdout_state() == before, f"/dev/stdout changed: {before} -> {dev_stdout_state()}"
    assert all(set(d) == set(docs[0]) for d in docs)
    return docs[0]


_FILE_SIZE_LIMITED = """
import os, resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails (EFBIG), as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))
os.execv(sys.argv[2], sys.argv[2:])
"""


def run_with_file_size_limit(limit: int, cmd: list, timeout: int = 300):
    """cmd (program and arguments) in a fresh process whose files may not grow past `limit` bytes: the kernel refuses
    such a write as it refuses one to a full disk. The CompletedProcess, text captured."""
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-c", _FILE_SIZE_LIMITED, str(limit), *map(str, cmd)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
