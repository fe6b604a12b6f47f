"""Data-parallel inference and evaluation (issue #31): a batch sharded over 4 (forced host)
CPU devices, and over two processes (``jax.distributed`` on localhost), gives the one-device
results bit for bit; the evaluation files are the same; errors name the argument.

The device count of a CPU process is fixed when it starts, so the multi-device runs are
subprocesses (as the training test's); each writes its results to files that this process
compares."""
import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from singref6d_jax.devices import parse_devices
from singref6d_jax.evaluate.io import atomic_open

ROOT = Path(__file__).resolve().parents[1]

# one process, 4 forced CPU devices: every comparison's two sides (one device / the mesh)
COMMON = r"""
import dataclasses, json, sys
import jax
import numpy as np
from singref6d_jax import sharding as shd
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.evaluate import run
from singref6d_jax.pipeline import PipelineConfig, encode_reference, infer
from testing.problems import pair_batch

ORACLE = PipelineConfig(depth="oracle", matcher="sift", crop_size=128)
EVAL = dict(n_pairs=6, seed=5, hw=(120, 160), batch_size=4, progress=False, verbose=False,
            config=ORACLE)
"""

FOUR_DEVICES = COMMON + r"""
from singref6d_jax.models import singref_depth as sd
from singref6d_jax.models.loftr import loftr
from testing import configs

out_dir = sys.argv[1]
assert jax.device_count() == 4, jax.devices()
mesh = shd.make_mesh(4)
pairs = [make_pair("box", angle_deg=20 + 5 * s, hw=(96, 128), distance=0.25, seed=s)
         for s in range(8)]
res = {}

def save(name, out):
    res[name] = {jax.tree_util.keystr(p): np.asarray(v)
                 for p, v in jax.tree_util.tree_flatten_with_path(jax.device_get(out))[0]}

def sharded_leaves(out):
    return all(isinstance(v, jax.Array) and len(v.sharding.device_set) == 4
               for v in jax.tree_util.tree_leaves(out))

def per_device(params, batch, cfg, cache=None):
    # the one-device run of each device's two rows, with the keys the batch gives them
    keys = jax.random.split(batch["key"], 8)
    outs = []
    for d in range(4):
        rows = {k: v[2 * d:2 * d + 2] for k, v in batch.items() if k != "key"}
        c = cache if cache is None or cache["depth"].shape[0] == 1 else \
            jax.tree_util.tree_map(lambda a: a[2 * d:2 * d + 2], cache)
        outs.append(jax.device_get(infer(params, {**rows, "pair_keys": keys[2 * d:2 * d + 2]},
                                         cfg, ref_cache=c)))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *outs)

b = pair_batch(pairs)
b["key"] = jax.random.PRNGKey(3)
save("oracle/one", per_device(None, b, ORACLE))
o = infer(None, shd.shard_batch(b, mesh), ORACLE)
res["oracle/sharded_outputs"] = sharded_leaves(o)
save("oracle/four", shd.gather(o))

mcfg = sd.SingRefDepthConfig(depth=configs.TINY_DAV2, scaler=configs.TINY_SCALER)
p = sd.init(jax.random.PRNGKey(0), mcfg)
tl = dataclasses.replace(configs.TINY_LOFTR, threshold=0.0)
params = {"depth": p["depth"], "scaler": p["scaler"],
          "matcher": loftr.init(jax.random.PRNGKey(1), tl)}
lcfg = PipelineConfig(depth="learned", matcher="loftr", depth_model=mcfg, loftr=tl,
                      crop_size=64, verify=configs.FAST_VERIFY)
bl = pair_batch(pairs, depth=False)
bl["key"] = jax.random.PRNGKey(4)
save("learned/one", per_device(params, bl, lcfg))
save("learned/four", shd.gather(infer(params, shd.shard_batch(bl, mesh), lcfg)))
ref1 = {k: bl[k][:1] for k in ("ref_rgb", "ref_mask", "K_ref")}
c1 = encode_reference(params, ref1, lcfg)
save("cache1/one", per_device(params, bl, lcfg, c1))
save("cache1/four", shd.gather(infer(params, shd.shard_batch(bl, mesh), lcfg, ref_cache=c1)))
refB = {k: bl[k] for k in ("ref_rgb", "ref_mask", "K_ref")}
cache = encode_reference(params, shd.shard_batch(refB, mesh), lcfg)
res["cache/sharded_outputs"] = sharded_leaves(cache)
cache_one = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[jax.device_get(
    encode_reference(params, {k: v[2 * d:2 * d + 2] for k, v in refB.items()}, lcfg))
    for d in range(4)])
save("cacheB/one", per_device(params, bl, lcfg, cache_one))
save("cacheB/four", shd.gather(infer(params, shd.shard_batch(bl, mesh), lcfg,
                                     ref_cache=cache)))
# per-pair keys: a pair's result does not depend on the batch it runs in
b4 = {k: v[:4] for k, v in b.items() if k != "key"}
save("pairkeys/key", {"T_query": infer(None, {**b4, "key": jax.random.PRNGKey(9)},
                                       ORACLE)["T_query"]})
save("pairkeys/pairs", {"T_query": infer(None, {**b4, "pair_keys": jax.random.split(
    jax.random.PRNGKey(9), 4)}, ORACLE)["T_query"]})
save("pairkeys/other", {"T_query": infer(None, {**b4, "key": jax.random.PRNGKey(10)},
                                         ORACLE)["T_query"]})
np.savez(f"{out_dir}/infer.npz", **{f"{k}|{n}": v for k, d in res.items()
                                    if isinstance(d, dict) for n, v in d.items()})
try:                                   # half of a batch on the mesh, half on the host
    infer(None, {**b, "query_rgb": shd.shard_batch({"x": b["query_rgb"]}, mesh)["x"]}, ORACLE)
except ValueError as e:
    res["mixed_error"] = str(e)
json.dump({k: v for k, v in res.items() if not isinstance(v, dict)},
          open(f"{out_dir}/flags.json", "w"))
run("synthetic", out=f"{out_dir}/eval1", **EVAL)
run("synthetic", out=f"{out_dir}/eval4", devices=4, **EVAL)

# singref6d pose --list, one pair at a time and on the 4 devices (5 pairs: a padded batch)
import cv2
from singref6d_jax import cli
items = []
for i, pr in enumerate(pairs[:5]):
    it = {}
    for side in ("query", "ref"):
        v = getattr(pr, side)
        it[side] = f"{out_dir}/p{i}_{side}.png"
        cv2.imwrite(it[side], v.rgb[..., ::-1])
        it[f"{side}_mask"] = f"{out_dir}/p{i}_{side}_mask.png"
        cv2.imwrite(it[f"{side}_mask"], v.mask.astype(np.uint8) * 255)
        it[f"{side}_depth"] = f"{out_dir}/p{i}_{side}_depth.png"
        cv2.imwrite(it[f"{side}_depth"], np.round(v.depth * 1000).astype(np.uint16))
    it["camera"] = f"{out_dir}/p{i}_camera.json"
    json.dump({"K_query": pr.query.K.tolist(), "K_ref": pr.ref.K.tolist(),
               "T_ref": pr.ref.T_m2c.tolist()}, open(it["camera"], "w"))
    items.append(it)
json.dump(items, open(f"{out_dir}/list.json", "w"))
assert cli.main(["pose", "--list", f"{out_dir}/list.json", "--out", f"{out_dir}/pose1.json"]) == 0
assert cli.main(["pose", "--list", f"{out_dir}/list.json", "--out", f"{out_dir}/pose4.json",
                 "--devices", "4"]) == 0
"""

TWO_PROCESSES = COMMON + r"""
port, pid, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
shd.initialize_distributed(f"127.0.0.1:{port}", 2, pid)
assert jax.process_count() == 2 and jax.device_count() == 2 and jax.local_device_count() == 1
run("synthetic", out=out, devices="all", **EVAL)
# the SPMD program (shard_map, the accelerators' path), forced on CPU: it runs, and gives
# the one-device poses up to float rounding
from singref6d_jax import pipeline as pl
pl._one_program_per_process = lambda mesh: False
run("synthetic", out=out + "_spmd", devices="all", **EVAL)
"""


def _env(devices: int) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


@pytest.fixture(scope="module")
def four(tmp_path_factory):
    d = tmp_path_factory.mktemp("four")
    p = subprocess.run([sys.executable, "-c", FOUR_DEVICES, str(d)], env=_env(4), cwd=d,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-4000:]
    return d


def _pairs_of(npz):
    z = np.load(npz)
    out = {}
    for k in z.files:
        name, leaf = k.split("|", 1)
        out.setdefault(name, {})[leaf] = z[k]
    return out


@pytest.mark.parametrize("case", ["oracle", "learned", "cache1", "cacheB"])
def test_infer_on_four_devices_equals_one_device_bit_for_bit(four, case):
    res = _pairs_of(four / "infer.npz")
    one, mesh = res[f"{case}/one"], res[f"{case}/four"]
    assert set(one) == set(mesh) and len(one) > 20
    for k in one:
        assert one[k].shape == mesh[k].shape, k
        assert np.array_equal(one[k], mesh[k]), k
    # not a vacuous comparison: poses were estimated (oracle) and nothing is NaN
    T = one["['T_query']"]
    assert T.shape == (8, 4, 4) and np.all(np.isfinite(T))
    if case == "oracle":
        assert one["['valid']"].sum() >= 6
    flags = json.loads((four / "flags.json").read_text())
    assert flags["oracle/sharded_outputs"] and flags["cache/sharded_outputs"]
    assert flags["mixed_error"].startswith("batch['ref_rgb']: got host data or one device, "
                                           "expected the sharding of batch['query_rgb']")


def test_pair_keys_are_the_keys_a_batch_key_gives(four):
    """``pair_keys = split(key, B)`` is the batch ``key`` (how a device runs its rows of a
    sharded batch); another key draws other hypotheses."""
    res = _pairs_of(four / "infer.npz")
    a, b = res["pairkeys/key"]["['T_query']"], res["pairkeys/pairs"]["['T_query']"]
    assert a.shape == b.shape == (4, 4, 4) and np.array_equal(a, b)
    assert not np.array_equal(a, res["pairkeys/other"]["['T_query']"])


_TIMING = {"time_s", "time_s_per_pair_median", "time_s_per_image_median", "wall_s", "runtime",
           "files"}


def _records(d: Path) -> list:
    rows = [json.loads(line) for line in (d / "per_pair.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in _TIMING} for r in rows]


def _csv(d: Path) -> list:
    (f,) = [p for p in d.glob("*.csv") if p.name != "per_pair.csv"]
    rows = list(csv.reader(f.open()))
    return [r[:-1] for r in rows]                  # the last column is the time


def _summary(d: Path) -> dict:
    doc = json.loads((d / "summary.json").read_text())
    return {k: v for k, v in doc.items() if k not in _TIMING}


def _same_evaluation(a: Path, b: Path):
    ra, rb = _records(a), _records(b)
    assert len(ra) == 6 and ra == rb
    assert sum(r["valid"] for r in ra) >= 2          # poses were estimated
    assert _csv(a) == _csv(b) and len(_csv(a)) >= 3
    sa, sb = _summary(a), _summary(b)
    assert sa == sb and sa["counts"]["attempted"] == 6
    assert (a / "pairs.json").read_text() == (b / "pairs.json").read_text()
    assert not list(a.glob("*.partial")) and not list(b.glob("*.partial"))


def test_evaluation_files_on_four_devices_equal_one_device(four):
    _same_evaluation(four / "eval1", four / "eval4")
    run1 = json.loads((four / "eval1" / "summary.json").read_text())["runtime"]
    run4 = json.loads((four / "eval4" / "summary.json").read_text())["runtime"]
    assert run1["devices"] == 1 and run4 == {"devices": 4, "processes": 1, "platform": "cpu"}


def test_pose_cli_on_four_devices_gives_the_one_by_one_poses(four):
    one = json.loads((four / "pose1.json").read_text())
    mesh = json.loads((four / "pose4.json").read_text())
    assert len(one) == len(mesh) == 5 and sum(r["valid"] for r in one) >= 3
    for a, b in zip(one, mesh):
        assert {k: v for k, v in a.items() if k != "timings"} == \
            {k: v for k, v in b.items() if k != "timings"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_write_the_one_process_files(four, tmp_path):
    """Two processes on localhost (``jax.distributed``, CPU collectives): each runs the rows of
    its device; process 0 alone writes, and its files are the one-device run's."""
    port = _free_port()
    outs = [tmp_path / "p0", tmp_path / "p1"]
    procs = [subprocess.Popen([sys.executable, "-c", TWO_PROCESSES, str(port), str(i),
                               str(outs[i])], env=_env(1), cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    errs = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        errs.append(err)
        assert p.returncode == 0, err[-4000:]
    _same_evaluation(four / "eval1", outs[0])
    assert not outs[1].exists()                      # only process 0 writes
    one, spmd = _records(four / "eval1"), _records(tmp_path / "p0_spmd")
    assert [r["status"] for r in one] == [r["status"] for r in spmd]
    for a, b in zip(one, spmd):
        Ta, Tb = np.array(a["T_est"]), np.array(b["T_est"])
        assert np.abs(Ta[:3, 3] - Tb[:3, 3]).max() < 0.02          # metres
        cos = (np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.0
    assert json.loads((outs[0] / "summary.json").read_text())["runtime"]["processes"] == 2


def test_device_arguments_are_checked():
    assert parse_devices("all") == 0 and parse_devices(None) == 0 and parse_devices("3") == 3
    for bad in ("0", "-2", "two", True):
        with pytest.raises(ValueError, match="--devices"):
            parse_devices(bad)


def test_mesh_errors_name_the_argument():
    import jax

    from singref6d_jax import sharding as shd
    from singref6d_jax.evaluate import run
    from singref6d_jax.pipeline import PipelineConfig, infer

    from singref6d_jax.data.synthetic import make_pair
    from testing.problems import pair_batch

    mesh = shd.make_mesh(1)
    n = len(jax.devices())
    with pytest.raises(ValueError, match=f"num_devices: got {n + 1}, expected <= {n}"):
        run("synthetic", n_pairs=2, devices=n + 1, progress=False, verbose=False)
    assert shd.local_rows(mesh, 3) == [0, 1, 2]
    sharded = shd.shard_batch({"query_rgb": np.zeros((2, 8, 8, 3), np.uint8), "key": None},
                              mesh)
    assert sharded["key"] is None and sharded["query_rgb"].shape == (2, 8, 8, 3)
    cfg = PipelineConfig(depth="oracle", matcher="sift", crop_size=64)
    b = pair_batch([make_pair("box", angle_deg=20, hw=(64, 80), distance=0.25, seed=0)] * 2)
    with pytest.raises(ValueError, match=r"pair_keys.*expected one PRNG key per pair"):
        infer(None, {**b, "pair_keys": np.zeros((3, 2), np.uint32)}, cfg)
    with pytest.raises(ValueError, match=r"pair_keys.*with batch\['key'\]"):
        infer(None, {**b, "key": jax.random.PRNGKey(0),
                     "pair_keys": np.zeros((2, 2), np.uint32)}, cfg)


def test_a_result_file_exists_only_when_complete(tmp_path):
    """What a killed run leaves: the ``.partial`` file, never a file under the result's name
    with part of the content."""
    path = tmp_path / "per_pair.jsonl"
    with pytest.raises(RuntimeError):
        with atomic_open(str(path)) as f:
            f.write('{"pair": 0}\n')
            raise RuntimeError("killed")
    assert not path.exists() and not list(tmp_path.iterdir())
    with atomic_open(str(path)) as f:
        f.write('{"pair": 0}\n')
        assert not path.exists()                     # not before the block ends
    assert path.read_text() == '{"pair": 0}\n'
