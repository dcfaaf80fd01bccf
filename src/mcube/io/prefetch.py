"""Read the input in a forked process while this one starts numba (the CLI's first half second).

An ``mcube extract`` begins on one core: reading the input (0.09 s for the
134-slice pancreas CT, nibabel's import and decompression for a NIfTI) and
importing numba with the extraction kernels (0.25 s), one after the other.
Both hold the GIL, so a thread cannot overlap them (measured: a DICOM read
next to a busy thread took 8 s instead of 0.07 s). A forked child can: it
runs :func:`mcube.io.load.load_volume` while the parent loads numba, and
hands the result back through a socket: arrays of a megabyte and more (the
voxels) out of band, each in a memfd of its own that the parent maps
without a copy (so each is freed with its array, as an allocation would
be), the rest pickled. Only a single-threaded process forks.

This is an accelerator only. On any failure in the child - the input's
(a missing file, a corrupt series) or the mechanism's - the parent loads in
its own process as it would have anyway, so every error message, exit code
and ``--debug`` traceback is the one the plain load gives. Linux only (fork,
``memfd_create``, ``send_fds``); used by the console command, whose
process has no other thread at that point (:func:`mcube.cli.main`), and
not for inputs that load as a memory map (:func:`worth_it`).
"""
from __future__ import annotations

import os
import pickle
import socket
import struct
import sys

#: Size prefix of the pickled header message.
_LEN = struct.Struct("<Q")
#: Arrays at least this big travel in memfds, smaller ones in the pickle.
_OUT_OF_BAND = 1 << 20
#: File descriptors one message can carry (Linux's SCM_MAX_FD is 253).
_MAX_FDS = 250


def worth_it(path) -> bool:
    """Whether loading ``path`` costs enough to overlap: not for .npy or uncompressed .nii
    files, which load as a memory map of the file (nothing read until used)."""
    name = os.fspath(path).lower()
    return not name.endswith((".npy", ".nii"))


def _threads_running() -> bool:
    import threading

    return threading.active_count() > 1


def supported() -> bool:
    return sys.platform.startswith("linux") and hasattr(os, "memfd_create") and hasattr(socket, "send_fds") \
        and hasattr(os, "fork")


class Pending:
    """A load running in a child process; :meth:`result` is its Volume(s), or None to load here.

    ``extra``: what ``then(volume)`` returned in the child (None if it raised).
    """

    def __init__(self, pid: int, sock: socket.socket):
        self._pid, self._sock = pid, sock
        self.extra = None

    def result(self):
        try:
            return self._receive()
        except Exception:  # the mechanism failed (or the child did): the caller loads itself
            return None
        finally:
            self._sock.close()
            try:
                os.waitpid(self._pid, 0)
            except OSError:
                pass

    def _receive(self):
        import mmap

        head = _recv_exact(self._sock, _LEN.size)
        (n,) = _LEN.unpack(head)
        if n == 0:
            return None  # the load failed in the child: it fails the same way here
        msg, fds, _, _ = socket.recv_fds(self._sock, n, _MAX_FDS)
        msg += _recv_exact(self._sock, n - len(msg))
        sizes, header = pickle.loads(msg)
        if len(fds) != len(sizes):
            for fd in fds:
                os.close(fd)
            return None
        buffers = []
        for fd, size in zip(fds, sizes):
            # one mapping per array: each goes when its array goes, as an allocation would
            with os.fdopen(fd, "rb", buffering=0) as fh:
                buffers.append(memoryview(mmap.mmap(fh.fileno(), size, mmap.MAP_SHARED,
                                                    mmap.PROT_READ | mmap.PROT_WRITE)))
        volume, self.extra = pickle.loads(header, buffers=buffers)
        return volume


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        if not chunk:
            raise EOFError("the loading process ended early")
        out += chunk
    return out


def start(path, then=None, **load_kwargs) -> Pending | None:
    """Fork a child that loads ``path``; None when this platform cannot.

    ``then(volume)``, run in the child after the load, computes something
    from the voxels while the parent is busy (its result: ``Pending.extra``).
    """
    if not supported() or _threads_running():
        return None  # (forking a process with other threads can leave the child on a lock they held)
    try:
        parent, child = socket.socketpair()
    except OSError:
        return None
    try:
        pid = os.fork()
    except OSError:
        parent.close()
        child.close()
        return None
    if pid == 0:  # the child: load, send, and leave without running the parent's exit handlers
        parent.close()
        try:
            _serve(child, path, load_kwargs, then)
        finally:
            os._exit(0)
    child.close()
    return Pending(pid, parent)


def _serve(sock: socket.socket, path, load_kwargs, then) -> None:
    try:
        from .load import load_volume

        volume = load_volume(path, **load_kwargs)
        extra = None
        if then is not None:
            try:
                extra = then(volume)
            except Exception:  # the parent computes it itself (and meets the error there)
                extra = None
        big: list = []
        # arrays of a megabyte and more (the voxels) out of band, the rest (affines...) in the pickle
        header = pickle.dumps((volume, extra), protocol=5,
                              buffer_callback=lambda b: b.raw().nbytes < _OUT_OF_BAND or big.append(b))
        if len(big) > _MAX_FDS:
            raise ValueError("too many arrays to pass")
        fds = []
        for b in big:
            raw = b.raw()
            fd = os.memfd_create("mcube-volume", getattr(os, "MFD_CLOEXEC", 0))
            fds.append(fd)
            with os.fdopen(fd, "wb", buffering=0, closefd=False) as fh:
                fh.write(raw)
        msg = pickle.dumps(([b.raw().nbytes for b in big], header), protocol=5)
    except BaseException:  # the parent loads itself and reports whatever this was
        sock.sendall(_LEN.pack(0))
        return
    sock.sendall(_LEN.pack(len(msg)))
    sent = socket.send_fds(sock, [msg], fds)
    sock.sendall(msg[sent:])  # (sendmsg may take only part of it)
