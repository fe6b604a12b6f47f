"""Loaders (BOP, NOCS REAL275, ClearPose), the DepthDataset interface and pair
construction, on small trees written here in the real on-disk formats."""

import json
import math
import os
import pickle

import cv2
import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from singref6d_jax.data import synthetic as synth
from singref6d_jax.data.base import (DatasetError, DepthDataset, Frame, InMemorySource,
                                     MissingFileError, split_scenes)
from singref6d_jax.data.bop import BOPDataset, split_folder_parts
from singref6d_jax.data.clearpose import ClearPoseDataset
from singref6d_jax.data.nocs import REAL275_K, NOCSDataset
from singref6d_jax.data.pairs import (BIN_EDGES, build_pairs, load_pairs, save_pairs,
                                      viewpoint_bin)
from testing.writers import write_bop_tree

HW = (40, 56)
K = synth.default_intrinsics(HW)


def _pose(seed, dist=0.4):
    rng = np.random.default_rng(seed)
    return synth.look_at_pose(dist, float(rng.uniform(0, 360)), float(rng.uniform(10, 70)),
                              float(rng.uniform(-30, 30))).astype(np.float64)


def _render(mesh, T, seed):
    return synth.render(mesh, T, K, HW, background="plain", seed=seed)


def _write_rgb(path, rgb):
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


# --------------------------------------------------------------------------- BOP tree
def write_bop(root, n_scenes=2, n_ims=2, depth_scale=0.1, ext=".png", *, split="test",
              gray=False, depth_ext=".png", depth_float=False, sensor=None, cam_model=None):
    """Toyota-Light-like tree (:func:`testing.writers.write_bop_tree`): obj 1 (box) in every
    image, with a discrete symmetry (offset in mm) and a second object's continuous symmetry
    in ``models_info.json``; returns ``(mesh, truth)``. The variants are the writer's."""
    sym = np.eye(4)
    sym[:3, :3] = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()
    sym[:3, 3] = [0.0, 0.0, 5.0]                                  # mm, to test conversion
    info = {"1": {"diameter": 155.0, "min_x": -60.0, "symmetries_discrete":
                  [sym.reshape(-1).tolist()]},
            "2": {"diameter": 80.0, "symmetries_continuous":
                  [{"axis": [0, 0, 1], "offset": [0, 0, 10.0]}]}}
    scenes = [[{"T": _pose(10 * s + im), "background": "plain", "seed": s * 7 + im}
               for im in range(n_ims)] for s in range(1, n_scenes + 1)]
    return write_bop_tree(root, scenes, hw=HW, K=K, models_info=info, split=split,
                          depth_scale=depth_scale, rgb_ext=ext, visib_fract=0.9, gray=gray,
                          depth_ext=depth_ext, depth_float=depth_float, sensor=sensor,
                          cam_model=cam_model)


def test_bop_roundtrip(tmp_path):
    mesh, truth = write_bop(tmp_path)
    ds = BOPDataset(tmp_path, "test")
    assert len(ds.records) == 4 and ds.counts["instances"] == 4
    assert ds.counts["images_without_annotations"] == 0
    for r in ds.records:
        T, v = truth[(r.scene_id, r.im_id)]
        np.testing.assert_allclose(r.K, K, atol=1e-5)
        (inst,) = r.instances
        assert inst.obj_id == 1 and inst.visib_fract == pytest.approx(0.9)
        np.testing.assert_allclose(inst.T_m2c, T, atol=1e-6)      # mm -> m
        f = ds.load(r)
        assert isinstance(f, Frame) and f.rgb.dtype == np.uint8 and f.rgb.shape == HW + (3,)
        np.testing.assert_array_equal(f.rgb, v.rgb)
        assert f.depth.dtype == np.float32
        np.testing.assert_allclose(f.depth, v.depth, atol=0.5e-4 + 1e-6)  # 0.1 mm steps
        np.testing.assert_array_equal(f.masks[1], v.mask)
        np.testing.assert_allclose(f.poses[1], T, atol=1e-6)
    o1, o2 = ds.objects[1], ds.objects[2]
    assert o1.diameter == pytest.approx(0.155) and o2.diameter == pytest.approx(0.08)
    assert o1.symmetries_discrete[0][2, 3] == pytest.approx(0.005)   # mm -> m
    assert o2.symmetries_continuous[0]["offset"] == pytest.approx([0, 0, 0.01])
    loaded = o1.load_mesh()
    np.testing.assert_allclose(np.sort(loaded.vertices, 0), np.sort(mesh.vertices, 0),
                               atol=1e-6)


def test_bop_jpg_and_unannotated_images_counted(tmp_path):
    write_bop(tmp_path, n_scenes=1, n_ims=1, ext=".jpg")
    extra = tmp_path / "test" / "000001" / "rgb" / "000007.jpg"
    assert cv2.imwrite(str(extra), np.zeros((8, 8, 3), np.uint8))
    ds = BOPDataset(tmp_path, "test")
    assert ds.counts["images_without_annotations"] == 1 and len(ds.records) == 1
    assert ds.records[0].rgb_path.endswith(".jpg")


def _edit_json(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def test_bop_errors(tmp_path):
    with pytest.raises(MissingFileError, match="nope"):
        BOPDataset(tmp_path / "nope")
    write_bop(tmp_path, n_scenes=1, n_ims=2)
    sd = tmp_path / "test" / "000001"
    p_gt = sd / "scene_gt.json"
    good = p_gt.read_text()

    _edit_json(p_gt, lambda d: d["1"][0].pop("cam_t_m2c"))
    with pytest.raises(DatasetError, match=r"scene_gt\.json.*im_id 1 gt 0.*cam_t_m2c"):
        BOPDataset(tmp_path)
    p_gt.write_text(good)

    _edit_json(p_gt, lambda d: d["0"][0].update(obj_id=9))
    with pytest.raises(DatasetError, match=r"scene_gt\.json.*unknown obj_id 9"):
        BOPDataset(tmp_path)
    p_gt.write_text(good)

    _edit_json(p_gt, lambda d: d["0"][0].update(cam_R_m2c=[1, 0, 0, 0, 2, 0, 0, 0, 1]))
    with pytest.raises(DatasetError, match="cam_R_m2c.*not a rotation"):
        BOPDataset(tmp_path)
    p_gt.write_text(good)

    _edit_json(sd / "scene_camera.json", lambda d: d["1"].pop("depth_scale"))
    with pytest.raises(DatasetError, match=r"scene_camera\.json.*im_id 1.*depth_scale"):
        BOPDataset(tmp_path)
    _edit_json(sd / "scene_camera.json", lambda d: d["1"].update(depth_scale=0.1))

    os.remove(sd / "rgb" / "000001.png")
    with pytest.raises(MissingFileError, match=r"rgb.*000001"):
        BOPDataset(tmp_path)
    assert cv2.imwrite(str(sd / "rgb" / "000001.png"), np.zeros((*HW, 3), np.uint8))

    os.remove(sd / "mask_visib" / "000000_000000.png")
    with pytest.raises(MissingFileError, match="000000_000000.png"):
        BOPDataset(tmp_path)
    lax = BOPDataset(tmp_path, require_masks=False)
    assert len(lax.records) == 2 and lax.counts["instances_without_mask"] == 1
    f = lax.load(lax.records[0])
    assert f.extras["missing_masks"] == [0] and not f.masks[1].any()

    os.remove(sd / "scene_gt.json")
    with pytest.raises(MissingFileError, match=r"scene_gt\.json"):
        BOPDataset(tmp_path)


def test_bop_itodd_gray_and_tif_depth(tmp_path):
    # ITODD: gray .tif images (8-bit, one channel), depth .tif (uint16); bop_toolkit's
    # dataset_params gives itodd gray_ext = depth_ext = ".tif"
    root = tmp_path / "itodd"
    mesh, truth = write_bop(root, n_scenes=1, n_ims=2, ext=".tif", gray=True,
                            depth_ext=".tif")
    ds = BOPDataset(root, "test")
    assert len(ds.records) == 2 and ds.dataset_name == "itodd"
    for r in ds.records:
        T, v = truth[(r.scene_id, r.im_id)]
        assert r.rgb_path.endswith(".tif") and r.depth_path.endswith(".tif")
        assert r.extras["modality"] == "gray"
        f = ds.load(r)
        g = cv2.cvtColor(v.rgb, cv2.COLOR_RGB2GRAY)
        assert f.rgb.shape == HW + (3,) and f.rgb.dtype == np.uint8
        for c in range(3):                               # gray repeated to 3 channels
            np.testing.assert_array_equal(f.rgb[..., c], g)
        np.testing.assert_allclose(f.depth, v.depth, atol=0.5e-4 + 1e-6)
        np.testing.assert_array_equal(f.masks[1], v.mask)
    # a stray .png next to the .tif: ITODD's own extension wins
    sd = root / "test" / "000001"
    assert cv2.imwrite(str(sd / "depth" / "000000.png"), np.zeros(HW, np.uint16))
    ds = BOPDataset(root, "test")
    assert ds.records[0].depth_path.endswith("000000.tif")
    # no depth file at all -> the error names the folder and the image id
    os.remove(sd / "depth" / "000001.tif")
    with pytest.raises(MissingFileError, match=r"depth.*missing depth image 000001"):
        BOPDataset(root, "test")


def test_bop_float_tif_depth(tmp_path):
    root = tmp_path / "itodd"
    mesh, truth = write_bop(root, n_scenes=1, n_ims=1, depth_ext=".tif", depth_float=True,
                            depth_scale=1.0)
    raw_path = root / "test" / "000001" / "depth" / "000000.tif"
    raw = cv2.imread(str(raw_path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.float32
    raw[0, 0] = np.nan                                # a hole stored as NaN -> invalid
    assert cv2.imwrite(str(raw_path), raw)
    ds = BOPDataset(root, "test")
    f = ds.load(ds.records[0])
    T, v = truth[(1, 0)]
    assert f.depth[0, 0] == 0.0 and not f.valid[0, 0] and np.isfinite(f.depth).all()
    np.testing.assert_allclose(f.depth.reshape(-1)[1:], v.depth.reshape(-1)[1:], atol=1e-6)


def test_bop_per_sensor_layout_and_cam_models(tmp_path):
    fx, fy, cx, cy = 50.0, 52.0, 27.5, 19.5
    pin = {"projection_model_type": "CameraModelType.LINEAR",
           "projection_params": [fx, fy, cx, cy], "image_width": HW[1], "image_height": HW[0]}
    root = tmp_path / "xyzibd"
    mesh, truth = write_bop(root, n_scenes=1, n_ims=2, sensor="photoneo", cam_model=pin)
    ds = BOPDataset(root, "test", sensor="photoneo")
    assert len(ds.records) == 2 and ds.sensor == "photoneo"
    for r in ds.records:
        np.testing.assert_allclose(r.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        assert "rgb_photoneo" in r.rgb_path and "depth_photoneo" in r.depth_path
        T, v = truth[(r.scene_id, r.im_id)]
        np.testing.assert_allclose(r.instances[0].T_m2c, T, atol=1e-6)
        f = ds.load(r)
        np.testing.assert_array_equal(f.masks[1], v.mask)
    # classic reading of a per-sensor tree: the error says which sensors there are
    with pytest.raises(MissingFileError, match=r"scene_camera\.json.*sensor=.*photoneo"):
        BOPDataset(root, "test")
    with pytest.raises(MissingFileError, match=r"rgb_kinect.*gray_kinect"):
        BOPDataset(root, "test", sensor="kinect")
    p_cam = root / "test" / "000001" / "scene_camera_photoneo.json"
    good = p_cam.read_text()
    # a fisheye (HOT3D) model has no 3x3 K: the error names the file and the model
    fish = dict(pin, projection_model_type="CameraModelType.FISHEYE624",
                projection_params=[fx, cx, cy] + [0.01] * 12)
    _edit_json(p_cam, lambda d: d["1"].update(cam_model=fish))
    with pytest.raises(DatasetError, match=r"scene_camera_photoneo\.json.*im_id 1.*"
                       r"FISHEYE624.*not a pinhole"):
        BOPDataset(root, "test", sensor="photoneo")
    p_cam.write_text(good)
    # a pinhole model with non-zero distortion terms, and both fields at once
    _edit_json(p_cam, lambda d: d["0"]["cam_model"].update(
        projection_params=[fx, fy, cx, cy, 0.1]))
    with pytest.raises(DatasetError, match=r"projection_params.*fx, fy, cx, cy"):
        BOPDataset(root, "test", sensor="photoneo")
    p_cam.write_text(good)
    _edit_json(p_cam, lambda d: d["0"].update(cam_K=K.reshape(-1).tolist()))
    with pytest.raises(DatasetError, match=r"both 'cam_K' and 'cam_model'"):
        BOPDataset(root, "test", sensor="photoneo")
    p_cam.write_text(good)
    _edit_json(p_cam, lambda d: d["0"].pop("cam_model"))
    with pytest.raises(DatasetError, match=r"im_id 0.*missing field 'cam_K'"):
        BOPDataset(root, "test", sensor="photoneo")


def test_bop_identity_split_types_and_object_names(tmp_path):
    root = tmp_path / "tless"
    write_bop(root, n_scenes=1, n_ims=1, split="test_primesense")
    ds = BOPDataset(root, "test_primesense")
    assert (ds.dataset_name, ds.split, ds.split_name, ds.split_type) == \
        ("tless", "test_primesense", "test", "primesense")
    assert split_folder_parts("test") == ("test", None)
    assert split_folder_parts("train_pbr") == ("train", "pbr")
    assert BOPDataset(str(root) + os.sep, "test_primesense").dataset_name == "tless"
    assert BOPDataset(root, "test_primesense", dataset_name="tlessx").dataset_name == "tlessx"
    # object names: none by default, from a mapping, a JSON file, or models_info "name"
    assert ds.objects[1].name is None
    ds = BOPDataset(root, "test_primesense", obj_names={1: "bracket", "2": "plug"})
    assert (ds.objects[1].name, ds.objects[2].name) == ("bracket", "plug")
    names = tmp_path / "names.json"
    names.write_text(json.dumps({"1": "clip"}))
    assert BOPDataset(root, "test_primesense", obj_names=str(names)).objects[1].name == "clip"
    _edit_json(root / "models" / "models_info.json", lambda d: d["2"].update(name="cap"))
    ds = BOPDataset(root, "test_primesense")
    assert (ds.objects[1].name, ds.objects[2].name) == (None, "cap")
    with pytest.raises(DatasetError, match=r"obj_names.*\[7\].*models_info"):
        BOPDataset(root, "test_primesense", obj_names={7: "ghost"})
    with pytest.raises(DatasetError, match=r"obj_names.*obj_id 1.*non-empty"):
        BOPDataset(root, "test_primesense", obj_names={1: ""})
    with pytest.raises(MissingFileError, match=r"obj_names.*nope\.json"):
        BOPDataset(root, "test_primesense", obj_names=str(tmp_path / "nope.json"))


# -------------------------------------------------------------------------- NOCS tree
def write_nocs(root, scenes=("scene_1", "scene_2"), n_ims=1):
    """REAL275-like: two objects per frame; gt_RTs with the NOCS scale folded into R."""
    meshes = {"bowl_a_norm": (synth.make_object("cylinder"), 2),
              "mug_b_norm": (synth.make_object("mug"), 6)}
    gtd = root / "gts" / "real_test"
    os.makedirs(gtd)
    truth = {}
    for si, sc in enumerate(scenes):
        sd = root / "real_test" / sc
        os.makedirs(sd)
        for im in range(n_ims):
            stem = sd / f"{im:04d}"
            Ts, views = [], []
            mask = np.full(HW, 255, np.uint8)
            depth = np.zeros(HW, np.float32)
            rgb = np.zeros(HW + (3,), np.uint8)
            for k, (name, (mesh, cid)) in enumerate(meshes.items()):
                T = _pose(100 * si + 10 * im + k, dist=0.5)
                T[0, 3] += (-0.06 if k == 0 else 0.06)
                v = _render(mesh, T, seed=k)
                Ts.append(T)
                views.append(v)
            # composite: nearest object wins
            z = np.stack([np.where(v.mask, v.depth, np.inf) for v in views])
            near = np.argmin(z, 0)
            anym = np.isfinite(z.min(0))
            for k, v in enumerate(views):
                sel = anym & (near == k)
                mask[sel] = k + 1
                depth[sel] = v.depth[sel]
                rgb[sel] = v.rgb[sel]
            depth[~anym] = 0.9
            _write_rgb(f"{stem}_color.png", rgb)
            assert cv2.imwrite(f"{stem}_depth.png", np.round(depth * 1000).astype(np.uint16))
            assert cv2.imwrite(f"{stem}_mask.png", mask)
            with open(f"{stem}_meta.txt", "w") as f:
                for k, (name, (_, cid)) in enumerate(meshes.items()):
                    f.write(f"{k + 1} {cid} {name}\n")
            scales = [0.2, 0.15]
            RTs = []
            for T, s in zip(Ts, scales):
                RT = T.copy()
                RT[:3, :3] = T[:3, :3] * s
                RTs.append(RT)
            gt = {"gt_class_ids": np.array([2, 6]), "gt_RTs": np.stack(RTs),
                  "gt_scales": np.ones((2, 3)), "gt_handle_visibility": np.array([1, 0])}
            with open(gtd / f"results_real_test_{sc}_{im:04d}.pkl", "wb") as f:
                pickle.dump(gt, f)
            truth[(sc, im)] = (Ts, scales, mask, depth, rgb)
    return truth


def test_nocs_roundtrip(tmp_path):
    truth = write_nocs(tmp_path)
    ds = NOCSDataset(tmp_path)
    assert len(ds.records) == 2 and ds.counts["instances"] == 4
    assert set(ds.objects) == {"bowl_a_norm", "mug_b_norm"}
    assert ds.objects["bowl_a_norm"].symmetric and not ds.objects["mug_b_norm"].symmetric
    for r in ds.records:
        Ts, scales, mask, depth, rgb = truth[(r.scene_id, r.im_id)]
        np.testing.assert_allclose(r.K, REAL275_K)
        for inst, T, s in zip(r.instances, Ts, scales):
            np.testing.assert_allclose(inst.T_m2c, T, atol=1e-6)   # scale removed from R
            assert inst.extras["nocs_scale"] == pytest.approx(s)
        assert r.instances[1].extras["handle_visible"] is False
        f = ds.load(r)
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_allclose(f.depth, np.round(depth * 1000) / 1000, atol=1e-6)
        np.testing.assert_array_equal(f.masks["bowl_a_norm"], mask == 1)
        np.testing.assert_array_equal(f.masks["mug_b_norm"], mask == 2)


def test_nocs_errors(tmp_path):
    write_nocs(tmp_path, scenes=("scene_1",))
    gt = tmp_path / "gts" / "real_test" / "results_real_test_scene_1_0000.pkl"
    d = pickle.loads(gt.read_bytes())
    bad = dict(d, gt_class_ids=np.array([2, 3]))
    gt.write_bytes(pickle.dumps(bad))
    with pytest.raises(DatasetError, match=r"results_real_test_scene_1_0000\.pkl.*gt_class_ids"):
        NOCSDataset(tmp_path)
    gt.write_bytes(pickle.dumps({k: v for k, v in d.items() if k != "gt_RTs"}))
    with pytest.raises(DatasetError, match=r"results_real_test_scene_1_0000\.pkl.*gt_RTs"):
        NOCSDataset(tmp_path)
    gt.write_bytes(pickle.dumps(d))
    os.remove(tmp_path / "real_test" / "scene_1" / "0000_meta.txt")
    with pytest.raises(MissingFileError, match="0000_meta.txt"):
        NOCSDataset(tmp_path)


# --------------------------------------------------------------------- ClearPose tree
def write_clearpose(root, scenes=("set1/scene1", "set1/scene2"), frames=(0, 1)):
    mesh = synth.make_object("cylinder")
    truth = {}
    for si, sc in enumerate(scenes):
        sd = root / sc
        os.makedirs(sd)
        meta = {}
        for fr in frames:
            T = _pose(50 + 10 * si + fr)
            v = _render(mesh, T, seed=fr)
            stem = sd / f"{fr:06d}"
            _write_rgb(f"{stem}-color.png", v.rgb)
            d_true = np.round(v.depth * 1000).astype(np.uint16)
            d_raw = np.where(v.mask, 0, d_true).astype(np.uint16)   # glass: no raw depth
            assert cv2.imwrite(f"{stem}-depth_true.png", d_true)
            assert cv2.imwrite(f"{stem}-depth.png", d_raw)
            assert cv2.imwrite(f"{stem}-label.png", v.mask.astype(np.uint8) * 5)
            meta[f"{fr:06d}"] = {"cls_indexes": np.array([[5]]), "poses": T[:3, :, None],
                                 "intrinsic_matrix": K.astype(np.float64),
                                 "factor_depth": np.array([[1000]]),
                                 "rotation_translation_matrix": np.eye(4)[:3]}
            truth[(sc, fr)] = (T, v, d_true, d_raw)
        scipy.io.savemat(str(sd / "metadata.mat"), meta)
    return truth


def test_clearpose_roundtrip_true_and_raw_depth(tmp_path):
    truth = write_clearpose(tmp_path)
    ds = ClearPoseDataset(tmp_path)
    assert len(ds.records) == 4 and set(ds.objects) == {5}
    for r in ds.records:
        T, v, d_true, d_raw = truth[(r.scene_id, r.im_id)]
        np.testing.assert_allclose(r.instances[0].T_m2c, T, atol=1e-6)
        np.testing.assert_allclose(r.K, K, atol=1e-5)
        f = ds.load(r)
        np.testing.assert_allclose(f.depth, d_true / 1000.0, atol=1e-7)
        np.testing.assert_array_equal(f.masks[5], v.mask)
        np.testing.assert_array_equal(f.rgb, v.rgb)
    raw = ClearPoseDataset(tmp_path, depth="raw", step=2)
    assert len(raw.records) == 2 and raw.counts["frames_skipped_by_step"] == 2
    r = raw.records[0]
    np.testing.assert_allclose(raw.load(r).depth, truth[(r.scene_id, r.im_id)][3] / 1000.0,
                               atol=1e-7)


def test_clearpose_errors(tmp_path):
    write_clearpose(tmp_path, scenes=("set1/scene1",), frames=(0,))
    sd = tmp_path / "set1" / "scene1"
    m = scipy.io.loadmat(str(sd / "metadata.mat"))
    e = m["000000"][0, 0]
    fields = {n: e[n] for n in e.dtype.names if n != "poses"}
    scipy.io.savemat(str(sd / "metadata.mat"), {"000000": fields})
    with pytest.raises(DatasetError, match=r"metadata\.mat.*frame 000000.*'poses'"):
        ClearPoseDataset(tmp_path)
    fields["poses"] = np.eye(4)[:3, :, None]
    scipy.io.savemat(str(sd / "metadata.mat"), {"000000": fields})
    os.remove(sd / "000000-label.png")
    with pytest.raises(MissingFileError, match="000000-label.png"):
        ClearPoseDataset(tmp_path)
    with pytest.raises(ValueError, match="depth"):
        ClearPoseDataset(tmp_path, depth="both")


# ----------------------------------------------------------------------- DepthDataset
def _frames(n_scenes=5, per_scene=2, empty=((2, 1),)):
    mesh = synth.make_object("box")
    out = []
    for s in range(n_scenes):
        for im in range(per_scene):
            T = _pose(s * 10 + im)
            v = _render(mesh, T, seed=im)
            depth = v.depth.copy()
            depth[:4, :4] = 9.5                       # beyond D_MAX: clamped
            depth[-3:, -3:] = 0.1                     # below D_MIN: clamped
            depth[4:6, :] = 0.0                       # invalid stripe
            if (s, im) in empty:
                depth[:] = 0.0
            out.append(Frame(rgb=v.rgb, depth=depth, valid=depth > 0, masks={1: v.mask},
                             poses={1: T.astype(np.float32)}, K=v.K, scene_id=s, im_id=im))
    return out


def test_depth_dataset_split_clamp_and_skip():
    frames = _frames()
    src = InMemorySource(frames)
    tr = DepthDataset(src, "train", seed=3)
    te = DepthDataset(src, "test", seed=3)
    assert len(tr.train_scenes) == 4 and len(tr.test_scenes) == 1
    assert set(tr.train_scenes).isdisjoint(tr.test_scenes)
    assert tr.train_scenes == DepthDataset(src, "train", seed=3).train_scenes
    assert {r.scene_id for r in tr.records} == set(tr.train_scenes)
    assert {r.scene_id for r in te.records} == set(te.test_scenes)
    n_empty_train = int(2 in tr.train_scenes)
    assert tr.stats["skipped_no_valid_depth"] == n_empty_train
    assert te.stats["skipped_no_valid_depth"] == 1 - n_empty_train
    assert len(tr) + len(te) == len(frames) - 1
    assert (2, 1) in tr.skipped + te.skipped
    item = tr[0]
    assert set(item) == {"rgb", "depth", "valid", "obj_mask", "K"}
    assert item["rgb"].dtype == np.uint8 and item["depth"].dtype == np.float32
    assert item["valid"].dtype == bool and item["obj_mask"].dtype == bool
    d, v = item["depth"], item["valid"]
    assert np.all(d[v] >= 0.3) and np.all(d[v] <= 8.0) and np.all(d[~v] == 0)
    assert d[0, 0] == pytest.approx(8.0) and d[-1, -1] == pytest.approx(0.3)
    assert not v[4:6].any()
    rec = tr.record(0)
    src_frame = frames[[(f.scene_id, f.im_id) for f in frames].index(rec.key)]
    np.testing.assert_array_equal(item["obj_mask"], src_frame.masks[1])
    with pytest.raises(IndexError):
        tr[len(tr)]


def test_split_scenes_and_explicit_test_scenes():
    tr, te = split_scenes(list(range(10)) * 3, 0.8, seed=0)
    assert len(tr) == 8 and len(te) == 2 and sorted(tr + te) == list(range(10))
    assert split_scenes(range(10), 0.8, seed=1) != (tr, te)      # seed matters
    assert split_scenes([7], 0.8) == ([7], [])
    src = InMemorySource(_frames(n_scenes=3, per_scene=1, empty=()))
    ds = DepthDataset(src, "test", test_scenes=[1])
    assert ds.test_scenes == [1] and [r.scene_id for r in ds.records] == [1]
    with pytest.raises(ValueError, match="test_scenes"):
        DepthDataset(src, "test", test_scenes=[42])
    with pytest.raises(ValueError, match="split"):
        DepthDataset(src, "val")


def test_depth_dataset_over_bop(tmp_path):
    write_bop(tmp_path, n_scenes=5, n_ims=1)
    ds = DepthDataset(BOPDataset(tmp_path), "train")
    assert len(ds) == 4 and ds.stats["skipped_no_valid_depth"] == 0
    item = ds[0]
    assert item["obj_mask"].any() and item["valid"].all()


# ------------------------------------------------------------------------------ pairs
def test_pairs_rules_bins_and_roundtrip(tmp_path):
    write_bop(tmp_path, n_scenes=3, n_ims=3)
    ds = BOPDataset(tmp_path)
    ps = build_pairs(ds.records, 20, seed=1, dataset="tyol")
    assert len(ps) == 20 and ps.stats["built"] == 20 and ps.stats["possible"] == 54
    poses = {(r.scene_id, r.im_id): r.instances[0].T_m2c for r in ds.records}
    for p in ps:
        assert p.obj_id == 1 and p.query.scene_id != p.ref.scene_id
        Rq = poses[(p.query.scene_id, p.query.im_id)][:3, :3].astype(np.float64)
        Rr = poses[(p.ref.scene_id, p.ref.im_id)][:3, :3].astype(np.float64)
        ang = Rotation.from_matrix(Rq @ Rr.T).magnitude()
        assert p.geodesic == pytest.approx(ang, abs=1e-4)
        assert BIN_EDGES[p.bin] <= ang + 1e-4 and ang - 1e-4 < BIN_EDGES[p.bin + 1]
    keys = [(p.query, p.ref) for p in ps]
    assert len(set(keys)) == len(keys)
    again = build_pairs(ds.records, 20, seed=1)
    assert [(p.query, p.ref) for p in again] == keys
    assert [(p.query, p.ref) for p in build_pairs(ds.records, 20, seed=2)] != keys
    assert sum(ps.stats["bin_counts"]) == 20
    path = tmp_path / "pairs" / "tyol.json"
    save_pairs(str(path), ps)
    back = load_pairs(str(path))
    assert [p.to_json() for p in back] == [p.to_json() for p in ps]
    assert back.meta["seed"] == 1 and back.meta["dataset"] == "tyol"
    # more than possible: all of them, reported
    allp = build_pairs(ds.records, 500, seed=0)
    assert allp.stats["requested"] == 500 and len(allp) == allp.stats["possible"] == 54


def test_viewpoint_bins():
    a = np.array([0.0, math.pi / 4 - 1e-9, math.pi / 4, math.pi / 2, 3 * math.pi / 4 - 1e-9,
                  3 * math.pi / 4, math.pi])
    np.testing.assert_array_equal(viewpoint_bin(a), [0, 0, 1, 2, 2, 3, 3])
    with pytest.raises(ValueError, match="angle"):
        viewpoint_bin(4.0)


def test_pairs_errors(tmp_path):
    write_bop(tmp_path, n_scenes=2, n_ims=1)
    ds = BOPDataset(tmp_path)
    with pytest.raises(ValueError, match="n_pairs"):
        build_pairs(ds.records, 0)
    with pytest.raises(ValueError, match="obj_ids"):
        build_pairs(ds.records, 5, obj_ids=[3])
    ps = build_pairs(ds.records, 2)
    path = tmp_path / "p.json"
    save_pairs(str(path), ps)
    doc = json.loads(path.read_text())
    del doc["pairs"][0]["ref"]["gt_id"]
    path.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=r"p\.json.*pairs\[0\]\.ref.*gt_id"):
        load_pairs(str(path))
    doc = json.loads(json.dumps({"format": "singref6d-pairs", "version": 1, "pairs": [
        {"obj_id": 1, "query": {"scene_id": 1, "im_id": 0, "gt_id": 0},
         "ref": {"scene_id": 2, "im_id": 0, "gt_id": 0}, "geodesic_rad": 0.1, "bin": 2}]}))
    path.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="bin 2 disagrees"):
        load_pairs(str(path))
    with pytest.raises(MissingFileError, match="missing.json"):
        load_pairs(str(tmp_path / "missing.json"))
