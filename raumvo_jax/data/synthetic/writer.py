"""The KITTI odometry layout of a synthetic sequence (see ``docs/INTERFACES.md``).

:func:`write_sequence` renders one sequence into a hidden folder and renames it into place only
when complete: ``sequences/NN/image_2/%06d.png`` (8-bit RGB stored as PNG), ``depth/%06d.npy``
((H, W) float32 m along the optical axis, 0 = sky), ``calib.txt``, ``times.txt`` and
``poses/NN.txt`` (``T_world_cam`` in the frame of the first camera, KITTI's convention).
"""

from __future__ import annotations

import io
import os
import shutil

import cv2
import numpy as np

from raumvo_jax._atomic import atomic_write_text, errors_name
from raumvo_jax.data.synthetic.renderer import Renderer
from raumvo_jax.data.synthetic.rig import STEREO_BASELINE, kitti_like_intrinsics
from raumvo_jax.data.synthetic.trajectory import make_trajectory
from raumvo_jax.data.textures import TextureAtlas, build_atlas

__all__ = ["write_sequence", "default_route_kind", "poses_text"]


def default_route_kind(index: int) -> str:
    """Route kind of sequence ``index``: even numbers drive a loop, odd ones never close one."""
    return "loop" if index % 2 == 0 else "noloop"


def _calib_text(K: np.ndarray) -> str:
    lines = []
    for name, tx in (("P0", 0.0), ("P1", -STEREO_BASELINE), ("P2", 0.0), ("P3", -STEREO_BASELINE)):
        P = np.concatenate([K, np.array([[tx * K[0, 0]], [0.0], [0.0]])], axis=1)
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.eye(4)[:3].reshape(-1)))
    return "\n".join(lines) + "\n"


def _write_text(path: str, text: str) -> None:
    atomic_write_text(path, text)


def _write_bytes(path: str, data) -> None:
    """Write ``data`` with Python's file object, so a failed write is an ``OSError`` with errno and
    path (``cv2.imwrite`` only returns False; ``np.save`` on a short write raises a bare OSError
    "N requested and M written")."""
    with errors_name(path), open(path, "wb") as f:
        f.write(data)


def _write_png(path: str, bgr8: np.ndarray, params) -> None:
    ok, data = cv2.imencode(".png", bgr8, params)
    if not ok:
        raise ValueError(f"{path}: cv2 could not encode a {bgr8.shape} {bgr8.dtype} image as PNG")
    _write_bytes(path, data.tobytes())


def _write_npy(path: str, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array)
    _write_bytes(path, buf.getbuffer())


def poses_text(poses: np.ndarray) -> str:
    """KITTI pose lines (12 floats, row-major 3x4) of (N, 4, 4) poses."""
    return "".join(" ".join(f"{v:.12e}" for v in T[:3].reshape(-1)) + "\n" for T in poses)


# Stored (uncompressed deflate) PNG without filtering: decoding is the loader's largest cost, so
# the dataset is written for reading speed (several times faster to encode and decode than a
# compressed PNG, at about twice the bytes; still smaller than the float32 depth file beside it;
# figures in docs/notes/issue-14-docs.md). Any PNG reader (KITTI tools included) reads these files.
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 0]
if hasattr(cv2, "IMWRITE_PNG_FILTER_NONE"):
    _PNG_FAST += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def write_sequence(root: str, index: int, num_frames: int, size, seed: int, atlas: TextureAtlas | None = None,
                   kind: str | None = None, noise_std: float = 0.0, mip_bias: float = 0.5, progress=None) -> dict:
    """Render and write sequence ``index`` (folder name ``%02d``) under ``root`` (KITTI layout).

    Writes into ``root/sequences/.NN.partial-PID`` and renames it to ``root/sequences/NN`` only
    after every frame, calib.txt, times.txt and ``root/poses/NN.txt`` are written, so a crash
    never leaves a sequence that looks complete. Returns a summary dict.
    """
    name = f"{index:02d}"
    kind = kind or default_route_kind(index)
    seq_seed = int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])
    atlas = atlas if atlas is not None else build_atlas(seed)
    traj, city = make_trajectory(seq_seed, num_frames, kind)
    K = kitti_like_intrinsics(size)
    renderer = Renderer(city, atlas, K, size, noise_std=noise_std, mip_bias=mip_bias, seed=seq_seed)
    seq_dir = os.path.join(root, "sequences")
    pose_dir = os.path.join(root, "poses")
    os.makedirs(seq_dir, exist_ok=True)
    os.makedirs(pose_dir, exist_ok=True)
    tmp = os.path.join(seq_dir, f".{name}.partial-{os.getpid()}")
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(os.path.join(tmp, "image_2"))
    os.makedirs(os.path.join(tmp, "depth"))
    _write_text(os.path.join(tmp, "calib.txt"), _calib_text(K))
    _write_text(os.path.join(tmp, "times.txt"), "".join(f"{t:.6e}\n" for t in traj.times))
    png = _PNG_FAST
    for i in range(num_frames):
        image, depth = renderer.render(traj.T_world_cam[i])
        # image is in [0, 1]: scale, round and saturate to uint8 in one cv2 pass, then to BGR
        bgr8 = cv2.cvtColor(cv2.convertScaleAbs(image, alpha=255.0), cv2.COLOR_RGB2BGR)
        _write_png(os.path.join(tmp, "image_2", f"{i:06d}.png"), bgr8, png)
        _write_npy(os.path.join(tmp, "depth", f"{i:06d}.npy"), depth)
        if progress is not None:
            progress(1)
    poses = traj.kitti_poses
    _write_text(os.path.join(pose_dir, f"{name}.txt"), poses_text(poses))
    final = os.path.join(seq_dir, name)
    if os.path.exists(final):
        shutil.rmtree(final)
    os.replace(tmp, final)
    length = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    return {"sequence": name, "frames": num_frames, "kind": kind, "length_m": length,
            "max_speed_mps": float(traj.speed.max()), "seed": seq_seed}
