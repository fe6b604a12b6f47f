"""A synthetic RGB-D :class:`~singref6d_jax.data.base.FrameSource` for depth fine-tuning.

Frames are rendered on demand with :func:`singref6d_jax.data.synthetic.render` (exact
z-buffered depth of one textured object in front of a textured background plane), so the
training loop, the scene-level split and the skip-and-count of frames without valid depth
can be exercised end to end without any dataset on disk.

Scenes: each scene has one object kind, one object texture and one background; its frames
are views of that object from seeded random viewpoints (azimuth, elevation, distance,
in-plane roll) with a random brightness gain. Everything is a deterministic function of
``seed`` (the same arguments give bit-identical frames).

Invalid depth: ``hole_fraction`` zeroes a seeded random fraction of the depth pixels
(sensor drop-out); frames listed in ``empty_frames`` get no valid depth at all (and are
skipped and counted by :class:`~singref6d_jax.data.base.DepthDataset`).

Units: metres; ``K`` float32 ``[3, 3]`` with pixel centres at integer coordinates; poses
``T_m2c`` float32 ``[4, 4]`` object -> camera.
"""

from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache
from typing import Sequence

import numpy as np

from singref6d_jax.data.base import (D_MAX, D_MIN, DepthDataset, Frame, FrameRecord,
                                     InstanceRecord, build_frame)
from singref6d_jax.data.synthetic import (BACKGROUNDS, OBJECT_KINDS, TEXTURES,
                                          default_intrinsics, look_at_pose, make_object,
                                          render)

__all__ = ["SyntheticSource", "synthetic_depth_dataset"]


@lru_cache(maxsize=None)
def _mesh(kind: str):
    return make_object(kind)


class SyntheticSource:
    """Rendered frames of ``n_scenes`` scenes with ``frames_per_scene`` views each.

    Args:
      n_scenes: number of scenes (>= 1); scene ids are ``0 .. n_scenes - 1``.
      frames_per_scene: views per scene (>= 1); image ids ``0 .. frames_per_scene - 1``.
      hw: ``(H, W)`` image size in pixels.
      seed: seeds every random choice.
      kinds: object kinds to cycle through (see ``synthetic.OBJECT_KINDS``).
      distance_range: camera-to-object-centre distance range in metres.
      hole_fraction: fraction in ``[0, 1)`` of depth pixels set invalid (0) per frame.
      empty_frames: ``(scene_id, im_id)`` pairs rendered with no valid depth.
      noise_std: Gaussian RGB noise std (0..255 units).
      cache_size: number of rendered frames kept in memory (LRU).
    Attributes:
      name: ``"synthetic"``. records: :class:`FrameRecord` list. counts: frame counts.
    """

    name = "synthetic"

    def __init__(self, n_scenes: int = 5, frames_per_scene: int = 4, *,
                 hw: tuple[int, int] = (480, 640), seed: int = 0,
                 kinds: Sequence[str] = OBJECT_KINDS,
                 distance_range: tuple[float, float] = (0.36, 0.5),
                 hole_fraction: float = 0.0, empty_frames: Sequence[tuple[int, int]] = (),
                 noise_std: float = 1.0, cache_size: int = 64):
        for name, v in (("n_scenes", n_scenes), ("frames_per_scene", frames_per_scene)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: got {v!r}, expected a positive int")
        try:
            H, W = int(hw[0]), int(hw[1])
        except Exception:
            raise ValueError(f"hw: got {hw!r}, expected (H, W) positive ints") from None
        if H < 8 or W < 8:
            raise ValueError(f"hw: got {tuple(hw)}, expected (H, W) with both >= 8")
        kinds = tuple(kinds)
        if not kinds or any(k not in OBJECT_KINDS for k in kinds):
            raise ValueError(f"kinds: got {kinds!r}, expected a non-empty subset of "
                             f"{OBJECT_KINDS}")
        d0, d1 = (float(distance_range[0]), float(distance_range[1]))
        if not (0 < d0 <= d1 and np.isfinite(d1)):
            raise ValueError(f"distance_range: got {tuple(distance_range)!r}, expected "
                             "0 < lo <= hi metres")
        if not (0.0 <= hole_fraction < 1.0):
            raise ValueError(f"hole_fraction: got {hole_fraction!r}, expected in [0, 1)")
        self.hw = (H, W)
        self.seed = int(seed)
        self.hole_fraction = float(hole_fraction)
        self.noise_std = float(noise_std)
        self.empty_frames = {(int(s), int(i)) for s, i in empty_frames}
        self._cache: OrderedDict = OrderedDict()
        self._cache_size = int(cache_size)
        K = default_intrinsics((H, W))
        rng = np.random.default_rng(self.seed)
        textures = sorted(TEXTURES)
        backgrounds = [b for b in BACKGROUNDS if b != "plain"]
        self.records: list[FrameRecord] = []
        for s in range(int(n_scenes)):
            kind = kinds[s % len(kinds)]
            tex = textures[int(rng.integers(len(textures)))]
            bg = backgrounds[int(rng.integers(len(backgrounds)))]
            for i in range(int(frames_per_scene)):
                az = float(rng.uniform(0, 360))
                el = float(rng.uniform(15, 60))
                dist = float(rng.uniform(d0, d1))
                roll = float(rng.uniform(-20, 20))
                gain = float(rng.uniform(0.6, 1.2))
                T = look_at_pose(dist, az, el, roll)
                inst = InstanceRecord(obj_id=kind, gt_id=0, T_m2c=T)
                self.records.append(FrameRecord(
                    dataset=self.name, scene_id=s, im_id=i, rgb_path="", depth_path=None,
                    depth_scale_m=1.0, K=K, instances=(inst,),
                    extras={"kind": kind, "texture": tex, "background": bg, "gain": gain,
                            "render_seed": self.seed * 100003 + s * 1009 + i}))
        self.counts = {"scenes": int(n_scenes), "frames": len(self.records),
                       "empty_frames": len(self.empty_frames)}

    def __len__(self) -> int:
        return len(self.records)

    def load(self, record: FrameRecord) -> Frame:
        """Render ``record`` (cached). Returns a :class:`Frame` whose ``depth`` is float32
        metres with ``0`` at invalid pixels and whose ``masks`` hold the object mask."""
        key = record.key
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        ex = record.extras
        view = render(_mesh(ex["kind"]), record.instances[0].T_m2c, record.K, self.hw,
                      texture=ex["texture"], background=ex["background"], gain=ex["gain"],
                      noise_std=self.noise_std, seed=ex["render_seed"])
        depth = view.depth.astype(np.float32)
        if key in self.empty_frames:
            depth = np.zeros_like(depth)
        elif self.hole_fraction > 0:
            hole = np.random.default_rng(ex["render_seed"] + 7).random(depth.shape)
            depth = np.where(hole < self.hole_fraction, 0.0, depth).astype(np.float32)
        frame = build_frame(record, view.rgb, depth, [view.mask])
        self._cache[key] = frame
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return frame

    def load_depth(self, record: FrameRecord) -> np.ndarray:
        """float32 ``[H, W]`` depth in metres (0 = invalid) of ``record``."""
        return self.load(record).depth


def synthetic_depth_dataset(split: str = "train", *, n_scenes: int = 5,
                            frames_per_scene: int = 4, hw: tuple[int, int] = (480, 640),
                            seed: int = 0, train_fraction: float = 0.8, split_seed: int = 0,
                            d_min: float = D_MIN, d_max: float = D_MAX,
                            **source_kwargs) -> DepthDataset:
    """A :class:`DepthDataset` over a :class:`SyntheticSource` (scene-level split with
    ``train_fraction`` of the scenes in ``"train"``, shuffled with ``split_seed``).

    Items: ``rgb`` uint8 ``[H, W, 3]``, ``depth`` float32 ``[H, W]`` metres clamped to
    ``[d_min, d_max]`` (0 = invalid), ``valid`` bool, ``obj_mask`` bool, ``K`` float32
    ``[3, 3]``.
    """
    src = SyntheticSource(n_scenes, frames_per_scene, hw=hw, seed=seed, **source_kwargs)
    return DepthDataset(src, split, train_fraction=train_fraction, seed=split_seed,
                        d_min=d_min, d_max=d_max)
