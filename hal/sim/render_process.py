"""The render process of the simulated camera in the loop of hardware (`hal.sim.camera`).

`start(look)` runs `python -m hal.sim.render_process READ_FD WRITE_FD`: a fresh interpreter (not a
fork of the caller, which has threads; no re-import of the caller's main script, as multiprocessing's
spawn would do) that talks over two pipes with `multiprocessing.connection` messages:

    parent → child   look (the `SimScene.look_kwargs()` that rebuild the scene), then per frame
                     (q, target pose, board pose or None), and None to end
    child → parent   ("ready", pid) once the scene is built, then ("frame", RGB uint8 (H, W, 3)) per
                     request (`SimScene.render_optics()`), or ("error", text)

The child ends when it reads None or the pipe closes (its parent is gone).  Its stdout and stderr
go to /dev/null (pybullet's banner): whatever fails is answered over the pipe.
"""
from __future__ import annotations

import os
import subprocess
import sys
from multiprocessing.connection import Connection


class _Duplex:
    """One connection object over the two pipes: `send` on one, `recv`/`poll` on the other."""

    def __init__(self, read_fd: int, write_fd: int):
        self._in, self._out = Connection(read_fd, writable=False), Connection(write_fd, readable=False)

    def send(self, obj) -> None:
        self._out.send(obj)

    def recv(self):
        return self._in.recv()

    def poll(self, timeout: float) -> bool:
        return self._in.poll(timeout)

    def close(self) -> None:
        self._in.close()
        self._out.close()


def start(look: dict) -> tuple[subprocess.Popen, _Duplex]:
    """The render process for a scene described by `look`, and the parent's end of its pipes."""
    to_child_r, to_child_w = os.pipe()
    to_parent_r, to_parent_w = os.pipe()
    try:
        process = subprocess.Popen([sys.executable, "-m", "hal.sim.render_process", str(to_child_r), str(to_parent_w)],
                                   pass_fds=(to_child_r, to_parent_w), stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except BaseException:
        for fd in (to_child_w, to_parent_r):
            os.close(fd)
        raise
    finally:
        os.close(to_child_r)
        os.close(to_parent_w)
    conn = _Duplex(to_parent_r, to_child_w)
    try:
        conn.send(look)
    except OSError:
        pass  # it died at once: the caller's first recv says so
    return process, conn


def serve(conn: _Duplex) -> None:
    """The child's loop (module doc)."""
    import numpy as np

    from hal.sim.scene import SimScene
    try:
        scene = SimScene(**conn.recv())
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid()))
    with scene:
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):
                return
            if request is None:
                return
            q, target_pose, board_pose = request
            try:
                scene.set_configuration(q)
                if not np.array_equal(target_pose, scene.target_pose()):
                    scene.set_target_pose(target_pose)
                if board_pose is not None and not np.array_equal(board_pose, scene.board_pose()):
                    scene.set_board_pose(board_pose)
                answer = ("frame", scene.render_optics())
            except Exception as exc:
                answer = ("error", f"{type(exc).__name__}: {exc}")
            try:
                conn.send(answer)
            except OSError:
                return


if __name__ == "__main__":
    serve(_Duplex(int(sys.argv[1]), int(sys.argv[2])))
