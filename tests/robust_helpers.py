"""Controllers that misbehave on purpose, for tests/test_robustness.py.

Importable as ``robust_helpers`` when ``tests/`` is on ``sys.path`` (pytest's rootdir insertion,
or ``PYTHONPATH=tests`` for a subprocess); registered with
``solvers.registry.register("nan-at-3", "robust_helpers", "NaNController")``.
"""

from __future__ import annotations

import numpy as np

from workbench.controller import Controller


class NaNController(Controller):
    """Zero defence, then a NaN input at its ``at``-th control call (a non-finite update)."""

    name = "nan-at-3"

    def __init__(self, *, at: int = 3):
        super().__init__()
        self.at = int(at)

    def reset(self, problem, rng):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        u = np.zeros((obs.x.shape[0], 2))
        if self.calls >= self.at:
            u[0, 0] = np.nan
        return u

    def summary(self):
        return {"nan_calls": float(self.calls)}


# ---------------------------------------------------------------------------- hostile files
def npy_bytes(header: dict, data: bytes = b"") -> bytes:
    """An .npy member with an arbitrary (possibly lying) header and ``data``."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + data


def policy_members(policy) -> dict:
    """{member name: .npy bytes} of a saved ``PolicyData`` (through its own writer)."""
    import io
    import zipfile

    import tempfile
    from pathlib import Path

    buf = io.BytesIO()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.npz"
        policy.save(path)
        buf.write(path.read_bytes())
    with zipfile.ZipFile(buf) as zf:
        return {info.filename: zf.read(info) for info in zf.infolist()}


def write_zip(path, members: dict, compression=None) -> None:
    import zipfile

    compression = zipfile.ZIP_STORED if compression is None else compression
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for name, data in members.items():
            zf.writestr(name, data)


def hostile_policies(folder, good) -> dict:
    """Hostile variants of the valid PolicyData ``good``, by name -> path.  Every one must be
    refused with one line naming the option (``workbench.policy.load_policy``)."""
    import zipfile
    from pathlib import Path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    members = policy_members(good)
    files = {}

    def put(name, mem, compression=None):
        files[name] = folder / f"{name}.npz"
        write_zip(files[name], mem, compression)

    # a compressed archive whose deflate stream of the actor is damaged
    put("deflate", members, zipfile.ZIP_DEFLATED)
    raw = bytearray(files["deflate"].read_bytes())
    with zipfile.ZipFile(files["deflate"]) as zf:
        info = zf.getinfo("actor.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for k in range(start + 2, start + min(info.compress_size, 40)):
        raw[k] ^= 0x5A
    files["deflate"].write_bytes(bytes(raw))
    # members whose headers declare absurd shapes
    put("huge-shape", {**members, "critic.npy": npy_bytes({"descr": "<f8", "fortran_order": False, "shape": (10**12,)})})
    put("huge-robots", {**members, "actor.npy": npy_bytes({"descr": "<f8", "fortran_order": False,
                                                           "shape": (10**9, good.actor.shape[1], 2)})})
    put("huge-text", {**members, "meta.npy": npy_bytes({"descr": "<U100000000", "fortran_order": False, "shape": ()})})
    put("lying-shape", {**members, "critic.npy": npy_bytes({"descr": "<f8", "fortran_order": False, "shape": (2, 36)},
                                                           b"\0" * 64)})
    put("object", {**members, "controller.npy": npy_bytes({"descr": "|O", "fortran_order": False, "shape": ()}, b"x")})
    put("complex", {**members, "critic.npy": npy_bytes({"descr": "<c16", "fortran_order": False, "shape": (2, 36)},
                                                       b"\0" * 16 * 72)})
    put("missing-actor", {k: v for k, v in members.items() if k != "actor.npy"})
    put("bad-header", {**members, "actor.npy": b"\x93NUMPY\x01\x00\x10\x00{'descr': 'x'}    \n"})
    put("not-npy", {**members, "actor.npy": b"hello"})
    put("many-members", {**members, **{f"x{i}.npy": members["format.npy"] for i in range(100)}})
    put("nan-beta", {**members, "beta.npy": npy_bytes({"descr": "<f8", "fortran_order": False, "shape": (2,)},
                                                      np.array([np.nan, 0.5]).tobytes())})
    put("deep-meta", {**members, "meta.npy": npy_bytes({"descr": "<U20000", "fortran_order": False, "shape": ()},
                                                       ("[" * 10000 + "]" * 10000).encode("utf-32-le"))})
    put("meta-list", {**members, "meta.npy": npy_bytes({"descr": "<U2", "fortran_order": False, "shape": ()},
                                                       "[]".encode("utf-32-le"))})
    put("neighbourhood-5", {**members, "neighbourhood.npy": npy_bytes({"descr": "<i8", "fortran_order": False, "shape": ()},
                                                                      np.int64(5).tobytes())})
    put("neighbourhood-huge", {**members, "neighbourhood.npy": npy_bytes({"descr": "<i8", "fortran_order": False, "shape": ()},
                                                                         np.int64(4 * 10**9).tobytes())})
    files["truncated"] = folder / "truncated.npz"
    files["truncated"].write_bytes(files["deflate"].read_bytes()[:300])
    files["empty-file"] = folder / "empty-file.npz"
    files["empty-file"].write_bytes(b"")
    return files
