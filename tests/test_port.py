"""Tests of checkpoints_port: torch-free reading/writing, the key table, inference, conversion, CLI."""
from __future__ import annotations

import collections
import io
import json
import math
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest
import torch

from checkpoints_port import (
    CheckpointError,
    check_state_dict,
    convert,
    expected_flax_shapes,
    expected_torch_shapes,
    export,
    flax_path,
    flax_to_torch,
    infer_config,
    load_converted,
    load_policy,
    read_state_dict,
    save_converted,
    torch_key,
    torch_to_flax,
    write_state_dict,
)
from checkpoints_port.mapping import flatten
from jaxnav.config import navdp, navdp_small, tiny, to_dict

TSV = Path("/work/shared/navdp/state_dict_shapes.tsv")
ROOT = Path(__file__).resolve().parents[1]
TINY_KW = dict(image_size=28, heads=4, vit_heads=2)


def tsv_shapes() -> dict[str, tuple]:
    rows = [ln.split("\t") for ln in TSV.read_text().strip().splitlines()[1:]]
    return {k: tuple(int(v) for v in s.strip("()").split(",") if v.strip()) for k, s in rows}


def random_state_dict(cfg=None, seed=0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shapes = expected_torch_shapes(cfg or tiny())
    return {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}


def to_torch(sd: dict) -> dict:
    return {k: torch.from_numpy(np.array(v)) for k, v in sd.items()}


def torch_bytes(t: torch.Tensor) -> bytes:
    t = t.detach().contiguous()
    return (t.view(torch.int16) if t.dtype == torch.bfloat16 else t).numpy().tobytes()


def assert_same(a: dict, b: dict):
    """Same keys in the same order, dtypes, shapes and bytes."""
    assert list(a) == list(b)
    for k in a:
        assert (a[k].dtype, a[k].shape) == (b[k].dtype, b[k].shape), k
        assert np.ascontiguousarray(a[k]).tobytes() == np.ascontiguousarray(b[k]).tobytes(), k


@pytest.fixture(scope="module")
def tiny_sd():
    return random_state_dict()


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory, tiny_sd):
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    torch.save(to_torch(tiny_sd), path)
    return path


# ---- the key table ----------------------------------------------------------------------


@pytest.mark.fullsize
def test_expected_shapes_reproduce_tsv():
    shapes = expected_torch_shapes(navdp())
    assert list(shapes.items()) == list(tsv_shapes().items())
    assert len(shapes) == 1062
    assert sum(math.prod(s) for s in shapes.values()) == 135_722_756
    assert sum(math.prod(s) for k, s in shapes.items() if not k.startswith("decoder_layer.")) == 133_356_164


def test_mapping_examples():
    assert flax_path("decoder.layers.3.multihead_attn.out_proj.weight") == (
        "decoder", "layers_3", "multihead_attn", "out_proj", "kernel")
    assert flax_path("rgbd_encoder.rgb_model.blocks.11.attn.qkv.weight") == (
        "rgbd_encoder", "rgb_model", "blocks_11", "attn", "qkv", "kernel")
    assert flax_path("decoder.layers.0.norm2.weight")[-1] == "scale"
    assert flax_path("cond_pos_embed.position_embedding.weight")[-2:] == ("position_embedding", "embedding")
    assert flax_path("decoder.layers.0.self_attn.in_proj_weight")[-1] == "in_proj_weight"
    assert flax_path("rgbd_encoder.rgb_model.blocks.0.ls2.gamma")[-2:] == ("ls2", "gamma")
    for key in tsv_shapes():
        assert torch_key(flax_path(key)) == key


def test_torch_to_flax_layouts(tiny_sd):
    params, extras = torch_to_flax(tiny_sd)
    assert set(extras) == {k for k in tiny_sd if k.startswith("decoder_layer.")}
    lin = params["decoder"]["layers_1"]["linear1"]["kernel"]
    np.testing.assert_array_equal(lin, tiny_sd["decoder.layers.1.linear1.weight"].T)
    conv = params["pixel_encoder"]["pixelgoal_encoder"]["patch_embed"]["proj"]["kernel"]
    torch_conv = tiny_sd["pixel_encoder.pixelgoal_encoder.patch_embed.proj.weight"]
    np.testing.assert_array_equal(conv, torch_conv.transpose(2, 3, 1, 0))
    back = flax_to_torch(params, extras)
    assert_same({k: back[k] for k in tiny_sd}, tiny_sd)


def test_flax_shapes_shape_level_match_mapping():
    got = flatten(expected_flax_shapes(tiny()))
    assert got[("decoder", "layers_0", "linear1", "kernel")] == (32, 64)
    assert got[("rgbd_encoder", "depth_model", "patch_embed", "proj", "kernel")] == (14, 14, 3, 32)
    assert not any(p[0] == "decoder_layer" for p in got)


@pytest.mark.parametrize("cfg", [tiny(), navdp(), navdp_small()], ids=["tiny", "navdp", "navdp-small"])
def test_flax_model_param_shapes_agree(cfg):
    from jaxnav.model.navdp import param_shapes

    got = {k: tuple(v.shape) for k, v in flatten(param_shapes(cfg)).items()}
    assert got == flatten(expected_flax_shapes(cfg))


# ---- reading ----------------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["flat", "state_dict", "module", "model_epoch"])
def test_reader_equals_torch(tmp_path, tiny_sd, layout):
    sd = to_torch(tiny_sd)
    obj = {
        "flat": sd,
        "state_dict": {"state_dict": sd},
        "module": {f"module.{k}": v for k, v in sd.items()},
        "model_epoch": {"model": sd, "epoch": 3, "note": b"bytes", "tags": {"a", "b"}},
    }[layout]
    torch.save(obj, tmp_path / "c.ckpt")
    assert_same(read_state_dict(tmp_path / "c.ckpt"), tiny_sd)


def test_reader_dtypes_views_and_strides(tmp_path):
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    sd = {
        "t": base.t(),  # non-contiguous
        "row": base[2],  # offset into a shared storage
        "step": base[:, ::2],
        "bf16": torch.randn(5).to(torch.bfloat16),
        "f16": torch.randn(2, 3).half(),
        "f64": torch.randn(3, dtype=torch.float64),
        "i64": torch.tensor(7),
        "i32": torch.arange(3, dtype=torch.int32),
        "u8": torch.arange(4, dtype=torch.uint8),
        "u16": torch.zeros(4, dtype=torch.uint16),
        "bool": torch.tensor([True, False]),
        "empty": torch.zeros(0, 3),
        "param": torch.nn.Parameter(torch.ones(2)),
    }
    torch.save(sd, tmp_path / "d.ckpt")
    got = read_state_dict(tmp_path / "d.ckpt")
    assert got["bf16"].dtype == ml_dtypes.bfloat16 and got["u16"].dtype == np.uint16
    for k, t in sd.items():
        assert got[k].shape == tuple(t.shape), k
        assert got[k].tobytes() == torch_bytes(t), k


def test_reader_module_state_dict_with_metadata(tmp_path):
    model = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.LayerNorm(3))
    torch.save(model.state_dict(), tmp_path / "m.ckpt")  # an OrderedDict with _metadata
    got = read_state_dict(tmp_path / "m.ckpt")
    assert list(got) == ["0.weight", "0.bias", "1.weight", "1.bias"]


def test_reader_ambiguous_wrapper(tmp_path):
    sd = {"w": torch.ones(2)}
    torch.save({"model": sd, "ema": sd}, tmp_path / "a.ckpt")
    with pytest.raises(CheckpointError, match="ambiguous.*'model', 'ema'"):
        read_state_dict(tmp_path / "a.ckpt")
    assert list(read_state_dict(tmp_path / "a.ckpt", key="ema")) == ["w"]


class _Evil:
    def __init__(self, call, arg):
        self.call, self.arg = call, arg

    def __reduce__(self):
        return self.call, (self.arg,)


def _torch_like_zip(path: Path, data_pkl: bytes):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", data_pkl)
        zf.writestr("archive/byteorder", "little")
        zf.writestr("archive/version", "3\n")


def test_malicious_pickles_are_refused(tmp_path):
    marker = tmp_path / "pwned"
    command = f"touch {marker}".encode()
    os_system = b"\x80\x02cos\nsystem\nX" + len(command).to_bytes(4, "little") + command + b"\x85R."  # os.system(cmd)
    evil_eval = pickle.dumps(_Evil(eval, f"open({str(marker)!r}, 'w')"), protocol=4)
    cases = [(os_system, "os.system"), (evil_eval, "builtins.eval")]
    _torch_like_zip(tmp_path / "big.ckpt", pickle.dumps(_Evil(bytearray, 1 << 40), protocol=2))
    with pytest.raises(CheckpointError, match=r"refused: checkpoint calls bytearray\(int\)"):
        read_state_dict(tmp_path / "big.ckpt")
    for i, (payload, name) in enumerate(cases):
        _torch_like_zip(tmp_path / f"z{i}.ckpt", payload)
        (tmp_path / f"p{i}.pkl").write_bytes(payload)
        with pytest.raises(CheckpointError, match=f"refused: checkpoint tries to load {name}"):
            read_state_dict(tmp_path / f"z{i}.ckpt")
        with pytest.raises(CheckpointError, match="plain pickle"):
            read_state_dict(tmp_path / f"p{i}.pkl")
    torch.save({"w": torch.ones(2), "hook": _Evil(os.system, f"touch {marker}")}, tmp_path / "t.ckpt")
    with pytest.raises(CheckpointError, match=r"refused: .*(posix|os)\.system"):
        read_state_dict(tmp_path / "t.ckpt")
    assert not marker.exists()


def test_unreadable_files(tmp_path, tiny_ckpt):
    data = tiny_ckpt.read_bytes()
    (tmp_path / "trunc.ckpt").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    torch.save({"w": torch.ones(2)}, tmp_path / "legacy.ckpt", _use_new_zipfile_serialization=False)
    for name, msg in [("trunc", "truncated or corrupt"), ("junk", "not a torch checkpoint"),
                      ("legacy", "legacy"), ("missing", "cannot read")]:
        with pytest.raises(CheckpointError, match=msg) as err:
            read_state_dict(tmp_path / f"{name}.ckpt")
        assert "\n" not in str(err.value)


def test_corrupt_archives_raise_checkpoint_errors_only(tmp_path):
    """Truncations and single-byte flips anywhere in a checkpoint, stored and deflated."""
    torch.save({"a.weight": torch.randn(4, 3), "b": torch.randn(5).half()}, tmp_path / "f.ckpt")
    with zipfile.ZipFile(tmp_path / "f.ckpt") as src, \
            zipfile.ZipFile(tmp_path / "d.ckpt", "w", zipfile.ZIP_DEFLATED) as dst:
        for n in src.namelist():
            dst.writestr(n, src.read(n))
    rng = np.random.default_rng(0)
    for name in ("f.ckpt", "d.ckpt"):
        data = (tmp_path / name).read_bytes()
        variants = [data[:n] for n in range(0, len(data), 11)]
        for pos, byte in zip(rng.integers(len(data), size=1000), rng.integers(256, size=1000)):
            variants.append(data[:pos] + bytes([byte]) + data[pos + 1:])
        for buf in variants:
            (tmp_path / "x.ckpt").write_bytes(buf)
            try:
                read_state_dict(tmp_path / "x.ckpt")
            except CheckpointError:
                pass


class _StorageRef:
    pass


class _TensorV3:
    def __init__(self, dtype, size, stride):
        self.args = (_StorageRef(), 0, size, stride, False, collections.OrderedDict(), dtype)

    def __reduce__(self):
        return torch._utils._rebuild_tensor_v3, self.args


class _TorchPickler(pickle.Pickler):
    def persistent_id(self, obj):
        return ("storage", torch.UntypedStorage, "0", "cpu", 8) if isinstance(obj, _StorageRef) else None


@pytest.mark.parametrize("dtype, size, stride, msg", [
    (torch.device, (2,), (1,), "refused: tensor of dtype"), (set, (2,), (1,), "refused: tensor of dtype"),
    (torch.float32, (1 << 14, 1 << 14), (0, 0), "overlaps itself")])
def test_crafted_tensor_records_are_refused(tmp_path, dtype, size, stride, msg):
    buf = io.BytesIO()
    _TorchPickler(buf, protocol=2).dump({"w": _TensorV3(dtype, size, stride)})
    _torch_like_zip(tmp_path / "c.ckpt", buf.getvalue())
    with zipfile.ZipFile(tmp_path / "c.ckpt", "a") as zf:
        zf.writestr("archive/data/0", bytes(8))
    with pytest.raises(CheckpointError, match=msg):
        read_state_dict(tmp_path / "c.ckpt")
    torch.save({"w": torch.ones(1).expand(1000)}, tmp_path / "e.ckpt")  # torch's own expanded view
    with pytest.raises(CheckpointError, match="overlaps itself"):
        read_state_dict(tmp_path / "e.ckpt")


def test_missing_storage_record(tmp_path):
    torch.save({"w": torch.ones(2)}, tmp_path / "s.ckpt")
    with zipfile.ZipFile(tmp_path / "s.ckpt") as src, zipfile.ZipFile(tmp_path / "cut.ckpt", "w") as dst:
        for n in src.namelist():
            if "/data/" not in n:
                dst.writestr(n, src.read(n))
    with pytest.raises(CheckpointError, match="missing record .*data/0"):
        read_state_dict(tmp_path / "cut.ckpt")


# ---- writing ----------------------------------------------------------------------------


def test_writer_round_trip_with_torch(tmp_path):
    rng = np.random.default_rng(1)
    sd = {
        "f32": rng.standard_normal((3, 4)).astype(np.float32).T,  # non-contiguous input
        "bf16": rng.standard_normal(5).astype(ml_dtypes.bfloat16),
        "f16": rng.standard_normal((2, 2)).astype(np.float16),
        "f64": rng.standard_normal(2),
        "i64": np.array(7),
        "i8": np.arange(-2, 2, dtype=np.int8),
        "bool": np.array([True, False]),
        "big": np.arange(3, dtype=">i4"),
        "empty": np.zeros((0, 3), np.float32),
        "nan": np.array([np.nan, -0.0, np.inf], np.float32),
    }
    write_state_dict(sd, tmp_path / "w.ckpt")
    for weights_only in (True, False):
        loaded = torch.load(tmp_path / "w.ckpt", weights_only=weights_only)
        assert list(loaded) == list(sd)
        for k, v in sd.items():
            assert tuple(loaded[k].shape) == v.shape, k
            assert torch_bytes(loaded[k]) == v.astype(v.dtype.newbyteorder("<")).tobytes(), k
    back = read_state_dict(tmp_path / "w.ckpt")
    assert_same(back, {k: v.astype(v.dtype.newbyteorder("=")) for k, v in sd.items()})


def test_writer_refuses_unknown_dtype(tmp_path):
    with pytest.raises(CheckpointError, match="no torch storage type"):
        write_state_dict({"s": np.array(["a"])}, tmp_path / "x.ckpt")
    assert not list(tmp_path.iterdir())


# ---- checks and inference ---------------------------------------------------------------


def test_strict_check_names_every_problem(tiny_sd):
    sd = dict(tiny_sd)
    del sd["decoder.layers.2.norm1.bias"], sd["critic_head.weight"]
    sd["extra.weight"] = np.zeros(3, np.float32)
    sd["action_head.bias"] = np.zeros(4, np.float32)
    with pytest.raises(CheckpointError) as err:
        check_state_dict(sd, tiny())
    msg = str(err.value)
    assert "2 missing: decoder.layers.2.norm1.bias, critic_head.weight" in msg
    assert "1 unexpected: extra.weight" in msg
    assert "1 mis-shaped: action_head.bias (4,) (expected (3,))" in msg
    assert "\n" not in msg
    assert check_state_dict(sd, tiny(), strict=False).unexpected == ("extra.weight",)
    assert check_state_dict(tiny_sd, tiny()).ok


def test_infer_config():
    shapes = expected_torch_shapes(tiny())
    assert infer_config(shapes, **TINY_KW) == tiny()
    assert infer_config(shapes, queries_per_frame=4, heads=4, vit_heads=2) == tiny()
    assert infer_config(tsv_shapes()) == navdp()
    assert infer_config(tsv_shapes(), image_size=224) == navdp()
    no_goals = {k: s for k, s in tsv_shapes().items() if not k.startswith(("pixel_encoder.", "image_encoder."))}
    assert infer_config(no_goals) == navdp().replace(pixel_goal=False, image_goal=False)
    with pytest.raises(CheckpointError, match="pass image_size or queries_per_frame"):
        infer_config(shapes, heads=4, vit_heads=2)
    with pytest.raises(CheckpointError, match="do not fit image_size 42"):
        infer_config(shapes, image_size=42, heads=4, vit_heads=2)
    with pytest.raises(CheckpointError, match="pass heads / vit_heads"):
        infer_config(shapes, image_size=28)
    with pytest.raises(CheckpointError, match="missing out_pos_embed.position_embedding.weight"):
        infer_config({k: s for k, s in shapes.items() if k != "out_pos_embed.position_embedding.weight"}, **TINY_KW)
    with pytest.raises(CheckpointError, match=r"out_pos_embed.position_embedding.weight has shape \(\), expected 2"):
        infer_config(shapes | {"out_pos_embed.position_embedding.weight": ()}, **TINY_KW)


@pytest.mark.parametrize("key, shape", [
    ("decoder.layers.0.linear1.weight", (7, 16)), ("layernorm.weight", (33,)),
    ("rgbd_encoder.rgb_model.blocks.0.mlp.fc1.weight", (5, 8)), ("rgbd_encoder.rgb_model.pos_embed", (10,)),
    ("rgbd_encoder.rgb_model.patch_embed.proj.weight", (8, 3)), ("action_head.weight", (4,))])
def test_one_damaged_tensor_is_the_one_named(key, shape):
    """Each size is voted on by every key that carries it, so the damaged key is named, not the healthy ones."""
    shapes = expected_torch_shapes(tiny()) | {key: shape}
    assert infer_config(shapes, **TINY_KW) == tiny()
    with pytest.raises(CheckpointError, match=rf"1 mis-shaped: {key} ") as err:
        check_state_dict(shapes, tiny())
    assert "missing" not in str(err.value) and "unexpected" not in str(err.value)


# ---- conversion -------------------------------------------------------------------------


def test_non_finite_and_integer_weights_are_named(tmp_path, tiny_sd):
    bad = dict(tiny_sd)
    bad["decoder.layers.1.linear1.weight"] = bad["decoder.layers.1.linear1.weight"].copy()
    bad["decoder.layers.1.linear1.weight"][0, 0] = np.nan
    bad["critic_head.bias"] = np.full(1, np.inf, np.float32)
    torch.save(to_torch(bad), tmp_path / "nan.ckpt")
    with pytest.raises(CheckpointError, match="NaN or inf: decoder.layers.1.linear1.weight, critic_head.bias$"):
        load_policy(tmp_path / "nan.ckpt", **TINY_KW)
    ints = dict(tiny_sd, **{"input_embed.bias": np.zeros(tiny_sd["input_embed.bias"].shape, np.int64)})
    torch.save(to_torch(ints), tmp_path / "int.ckpt")
    with pytest.raises(CheckpointError, match=r"not floating point: input_embed.bias \(int64\)"):
        load_policy(tmp_path / "int.ckpt", **TINY_KW)
    _, params = load_policy(tmp_path / "nan.ckpt", strict=False, **TINY_KW)  # non-strict reads what is there
    back = flax_to_torch(params)
    assert np.isnan(back["decoder.layers.1.linear1.weight"][0, 0]) and np.isinf(back["critic_head.bias"]).all()
    np.testing.assert_array_equal(back["decoder.layers.1.linear1.weight"], bad["decoder.layers.1.linear1.weight"])


def test_convert_export_round_trip(tmp_path, tiny_sd, tiny_ckpt):
    cfg = convert(tiny_ckpt, tmp_path / "conv", **TINY_KW)
    assert cfg == tiny()
    assert json.loads((tmp_path / "conv" / "config.json").read_text()) == to_dict(tiny())
    export(tmp_path / "conv", tmp_path / "back.ckpt")
    assert_same(read_state_dict(tmp_path / "back.ckpt"), tiny_sd)
    loaded = torch.load(tmp_path / "back.ckpt")  # NavDP's loader: a flat state_dict
    assert list(loaded) == list(tiny_sd)
    cfg_dir, params_dir = load_policy(tmp_path / "conv")
    cfg_file, params_file = load_policy(tiny_ckpt, **TINY_KW)
    assert cfg_dir == cfg_file == tiny()
    assert_same(flatten(params_dir), {k: flatten(params_file)[k] for k in flatten(params_dir)})
    with pytest.raises(CheckpointError, match="already holds"):
        convert(tiny_ckpt, tmp_path / "conv", **TINY_KW)


def test_convert_non_strict_carries_unknown_keys(tmp_path, tiny_sd):
    sd = {**tiny_sd, "ema.step": np.array(5)}
    write_state_dict(sd, tmp_path / "x.ckpt")
    with pytest.raises(CheckpointError, match="1 unexpected: ema.step"):
        convert(tmp_path / "x.ckpt", tmp_path / "strict", **TINY_KW)
    convert(tmp_path / "x.ckpt", tmp_path / "loose", strict=False, **TINY_KW)
    _, _, extras = load_converted(tmp_path / "loose")
    assert set(extras) == {"ema.step", *(k for k in sd if k.startswith("decoder_layer."))}
    export(tmp_path / "loose", tmp_path / "back.ckpt")
    assert_same(read_state_dict(tmp_path / "back.ckpt"), sd)


def test_save_converted_keeps_bfloat16(tmp_path, tiny_sd):
    sd = {k: v.astype(ml_dtypes.bfloat16) for k, v in tiny_sd.items()}
    params, extras = torch_to_flax(sd)
    save_converted(tmp_path / "bf", tiny(), params, extras)
    _, params2, extras2 = load_converted(tmp_path / "bf")
    got, want = flax_to_torch(params2, extras2), flax_to_torch(params, extras)
    assert got["decoder_layer.norm1.weight"].dtype == ml_dtypes.bfloat16
    assert_same(got, {k: want[k] for k in got})


def test_nav_dp_loader_accepts_export(tmp_path, tiny_ckpt):
    import torch_navdp as tn
    convert(tiny_ckpt, tmp_path / "conv", **TINY_KW)
    export(tmp_path / "conv", tmp_path / "back.ckpt")
    model = tn.NavDPTorch(tiny())
    missing, unexpected = tn.nav_dp_load(model, tmp_path / "back.ckpt")
    assert missing == [] and unexpected == []


# ---- CLI --------------------------------------------------------------------------------


def cli(*args, cwd=ROOT):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", "checkpoints_port", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def test_cli_inspect(tiny_ckpt):
    res = cli("inspect", tiny_ckpt, "--image-size", 28, "--heads", 4, "--vit-heads", 2)
    assert res.returncode == 0, res.stderr
    assert "tensors: 304" in res.stdout and "problems: no problems" in res.stdout
    assert "decoder_layer: 18 tensors" in res.stdout


@pytest.mark.parametrize("args, msg", [
    (("inspect", "/nonexistent.ckpt"), "cannot read"),
    (("inspect", "{trunc}"), "truncated or corrupt"),
    (("inspect", "{ckpt}"), "pass image_size or queries_per_frame"),
    (("convert", "{ckpt}"), "required: out_dir"),
    (("frobnicate",), "invalid choice"),
    (("export", "{tmp}", "{tmp}/x.ckpt"), "no config.json"),
])
def test_cli_errors(tmp_path, tiny_ckpt, args, msg):
    (tmp_path / "trunc.ckpt").write_bytes(tiny_ckpt.read_bytes()[:1000])
    fill = dict(trunc=tmp_path / "trunc.ckpt", ckpt=tiny_ckpt, tmp=tmp_path)
    res = cli(*(a.format(**fill) for a in args))
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and msg in lines[0], res.stderr


def sample_inputs(cfg, b=1, g=2, seed=0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    s, p = cfg.image_size, cfg.predict_size
    return {
        "goal": np.array([[2.0, 0.5, 1.0]] * b, np.float32),
        "images": rng.random((b, cfg.memory_size, s, s, 3), np.float32),
        "depths": 5 * rng.random((b, s, s, 1), np.float32),
        "init_noise": rng.standard_normal((b, g, p, 3), np.float32),
        "step_noise": rng.standard_normal((cfg.diffusion_steps, b, g, p, 3), np.float32),
    }


@pytest.mark.parametrize("change, msg", [
    (lambda d: d.pop("depths"), "missing arrays ['depths']"),
    (lambda d: d.update(images=d["images"][:, :1]), "images (1, 1, 28, 28, 3) (expected (1, 2, 28, 28, 3))"),
    (lambda d: d["goal"].__setitem__((0, 0), np.nan), "['goal'] hold NaN or inf"),
])
def test_cli_sample_rejects_bad_inputs(tmp_path, tiny_ckpt, change, msg):
    inputs = sample_inputs(tiny())
    change(inputs)
    np.savez(tmp_path / "in.npz", **inputs)
    res = cli("sample", "--checkpoint", tiny_ckpt, "--inputs", tmp_path / "in.npz", "--out", tmp_path / "out.npz",
              *("--image-size", 28, "--heads", 4, "--vit-heads", 2))
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], res.stderr


def test_cli_sample_matches_torch_reference(tmp_path):
    import torch_navdp as tn
    ref = tn.random_init_(tn.NavDPTorch(tiny()), seed=0).eval()
    torch.save(ref.state_dict(), tmp_path / "ref.ckpt")
    convert(tmp_path / "ref.ckpt", tmp_path / "conv", **TINY_KW)
    inputs = sample_inputs(tiny())
    np.savez(tmp_path / "in.npz", **inputs)
    res = cli("sample", "--checkpoint", tmp_path / "conv", "--inputs", tmp_path / "in.npz",
              "--out", tmp_path / "out.npz")
    assert res.returncode == 0, res.stderr
    with np.load(tmp_path / "out.npz") as out:
        traj, critic = out["trajectories"], out["critic"]
    want_traj, want_critic = ref.predict_pointgoal_action(*(torch.from_numpy(v) for v in inputs.values()))
    np.testing.assert_allclose(traj, want_traj.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(critic, want_critic.numpy(), atol=1e-4, rtol=0)
