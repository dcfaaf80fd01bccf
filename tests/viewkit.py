"""Helpers for the `mcube view` tests: phantoms, an in-process server, HTTP without a browser."""
from __future__ import annotations

import http.client
import json
import struct
import threading
import time
from pathlib import Path

import numpy as np

from mcube.model import Volume

#: Patient-space geometry of the orientation phantom: the index axis i runs to
#: the patient's RIGHT (-x in LPS), so a viewer that drew index space would
#: put the marker on the wrong side.
PHANTOM_AFFINE = np.array([[-2.0, 0, 0, 60.0], [0, 2.0, 0, -50.0], [0, 0, 2.0, -40.0], [0, 0, 0, 1]])
#: Centre of the body and of the marker (LPS mm): the marker is 45 mm to the patient's left.
BODY_CENTRE = np.array([0.0, 0.0, 0.0])
MARKER_CENTRE = np.array([45.0, 0.0, 0.0])


def orientation_phantom(shape=(60, 50, 40)) -> Volume:
    """int16 'CT': air, a 'bone' ball of radius 25 mm, and a ball of 9 mm on the patient's left."""
    ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=float) for n in shape], indexing="ij"), -1)
    xyz = ijk @ PHANTOM_AFFINE[:3, :3].T + PHANTOM_AFFINE[:3, 3]
    body = np.linalg.norm(xyz - BODY_CENTRE, axis=-1) < 25
    marker = np.linalg.norm(xyz - MARKER_CENTRE, axis=-1) < 9
    data = np.where(body | marker, 800, -1000).astype(np.int16)
    return Volume(data, PHANTOM_AFFINE.copy(), meta={"modality": "CT"})


def write_nifti(volume: Volume, path: Path) -> Path:
    """The volume as NIfTI (RAS affine, as the format says)."""
    import nibabel as nib

    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ volume.affine
    img = nib.Nifti1Image(np.asarray(volume.data), ras)
    img.set_qform(ras, code=1)
    img.set_sform(ras, code=1)
    nib.save(img, str(path))
    return path


def label_phantom(shape=(40, 36, 30)) -> Volume:
    """A 3-label map on a 1.5 mm grid: two boxes and a ball (TotalSegmentator ids 1 spleen, 5 liver, 3 kidney_left)."""
    data = np.zeros(shape, np.uint8)
    data[4:16, 5:20, 4:14] = 5
    data[22:34, 6:18, 6:20] = 1
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    data[(i - 20) ** 2 + (j - 27) ** 2 + (k - 22) ** 2 < 36] = 3
    aff = np.diag([1.5, 1.5, 1.5, 1.0])
    return Volume(data, aff, kind="labels")


class Server:
    """`mcube view`'s server on a model, in a thread of this process."""

    def __init__(self, model, export_dir: Path, host: str = "127.0.0.1"):
        from mcube.serve import serve

        self._box: dict = {}
        self._thread = threading.Thread(target=self._run, args=(serve, model, export_dir, host), daemon=True)
        self._thread.start()
        end = time.monotonic() + 60
        while "url" not in self._box:
            if "error" in self._box:
                raise self._box["error"]
            if time.monotonic() > end:
                raise RuntimeError("server did not start")
            time.sleep(0.02)
        self.url = self._box["url"]
        self.token = self.url.split("token=")[1]
        self.port = int(self.url.split(":")[2].split("/")[0])
        self.base = self.url.split("/?")[0]

    def _run(self, serve, model, export_dir, host):
        try:
            serve(model, host=host, export_dir=export_dir, open_browser=False,
                  ready=lambda url, stop: self._box.update(url=url, stop=stop))
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            self._box["error"] = exc

    def request(self, method: str, path: str, *, token: bool = True, headers: dict | None = None,
                body: bytes | None = None) -> tuple[int, dict, bytes]:
        """(status, headers, body) of one raw HTTP request; ``path`` is sent as is."""
        h = {"Host": f"127.0.0.1:{self.port}"}
        if token:
            h["X-Mcube-Token"] = self.token
        h.update(headers or {})
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=120)
        try:
            conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
            for k, v in h.items():
                if v is not None:
                    conn.putheader(k, v)
            if body is not None:
                conn.putheader("Content-Length", str(len(body)))
            conn.endheaders(body)
            r = conn.getresponse()
            return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
        finally:
            conn.close()

    def json(self, path: str, **kw):
        status, _, body = self.request("GET", path, **kw)
        assert status == 200, (path, status, body[:200])
        return json.loads(body)

    def post_json(self, path: str, obj) -> tuple[int, dict]:
        status, _, body = self.request("POST", path, body=json.dumps(obj).encode(),
                                       headers={"Content-Type": "application/json",
                                                "Origin": f"http://127.0.0.1:{self.port}"})
        return status, (json.loads(body) if status == 200 else {"error": body.decode(errors="replace")})

    def stop(self):
        self._box["stop"]()
        self._thread.join(30)


def parse_meshes(buf: bytes) -> tuple[dict, list[tuple[np.ndarray, np.ndarray]]]:
    """The wire format of mcube.render.view.pack_meshes, read independently."""
    assert buf[:4] == b"MCV1"
    n = struct.unpack("<I", buf[4:8])[0]
    head = json.loads(buf[8:8 + n])
    parts = []
    for p in head["parts"]:
        pos = np.frombuffer(buf, "<f4", p["nv"] * 3, p["pos"]).reshape(-1, 3)
        idx = np.frombuffer(buf, "<u4", p["nf"] * 3, p["idx"]).reshape(-1, 3)
        parts.append((pos, idx))
    return head, parts
