"""``python -m checkpoints_port {inspect,convert,export,sample}``; errors exit non-zero with one line."""
from __future__ import annotations

import argparse
import json
import zipfile
from collections import Counter

import numpy as np

from jaxnav.cli import input_errors
from jaxnav.config import PolicyConfig, to_dict

from .convert import convert, export, load_policy
from .mapping import check_state_dict, infer_config
from .torch_reader import read_state_dict


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"error: {message}\n")


def _infer_kw(args) -> dict:
    return {
        "image_size": args.image_size,
        "queries_per_frame": args.queries_per_frame,
        "heads": args.heads,
        "vit_heads": args.vit_heads,
    }


def _inspect(args):
    state_dict = read_state_dict(args.ckpt)
    cfg = infer_config(state_dict, **_infer_kw(args))
    tensors, numbers = Counter(), Counter()
    for key, arr in state_dict.items():
        module = key.split(".")[0]
        tensors[module] += 1
        numbers[module] += arr.size
    print("inferred config:", json.dumps(to_dict(cfg)))
    print(f"tensors: {len(state_dict)}, numbers: {sum(numbers.values()):,}")
    for module in tensors:
        print(f"  {module}: {tensors[module]} tensors, {numbers[module]:,} numbers")
    print("problems:", check_state_dict(state_dict, cfg, strict=False))


def _convert(args):
    cfg = convert(args.ckpt, args.out_dir, strict=not args.no_strict, overwrite=args.overwrite, **_infer_kw(args))
    print(f"converted {args.ckpt} -> {args.out_dir} ({cfg.decoder_depth}-layer decoder, token_dim {cfg.token_dim})")


def _export(args):
    export(args.src_dir, args.ckpt)
    print(f"exported {args.src_dir} -> {args.ckpt}")


SAMPLE_INPUTS = ("goal", "images", "depths", "init_noise", "step_noise")  # replay_pointgoal's argument order


def sample_input_shapes(cfg: PolicyConfig, batch: int, samples: int) -> dict[str, tuple]:
    """Shapes ``sample`` expects in its inputs npz."""
    s, p, a = cfg.image_size, cfg.predict_size, cfg.action_dim
    return {
        "goal": (batch, 3),
        "images": (batch, cfg.memory_size, s, s, 3),
        "depths": (batch, s, s, 1),
        "init_noise": (batch, samples, p, a),
        "step_noise": (cfg.diffusion_steps, batch, samples, p, a),
    }


def load_sample_inputs(path, cfg: PolicyConfig) -> dict[str, np.ndarray]:
    """Read and validate the ``sample`` inputs (names, shapes, finite float values)."""
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not an npz archive")
        with data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{path}: unreadable npz: {e}") from None
    if "goal" not in arrays or arrays["goal"].ndim != 2:
        raise ValueError(f"{path}: needs goal (B, 3)")
    if "init_noise" not in arrays or arrays["init_noise"].ndim != 4:
        raise ValueError(f"{path}: needs init_noise (B, G, {cfg.predict_size}, {cfg.action_dim})")
    expected = sample_input_shapes(cfg, arrays["goal"].shape[0], arrays["init_noise"].shape[1])
    missing = [k for k in expected if k not in arrays]
    unexpected = [k for k in arrays if k not in expected]
    if missing or unexpected:
        raise ValueError(f"{path}: missing arrays {missing}, unexpected arrays {unexpected}")
    wrong = [f"{k} {arrays[k].shape} (expected {s})" for k, s in expected.items() if arrays[k].shape != s]
    if wrong:
        raise ValueError(f"{path}: wrong shapes: {', '.join(wrong)}")
    not_float = [k for k in expected if not np.issubdtype(arrays[k].dtype, np.floating)]
    if not_float:
        raise ValueError(f"{path}: arrays {not_float} are not floating point")
    out = {k: arrays[k].astype(np.float32) for k in expected}
    bad = [k for k, v in out.items() if not np.isfinite(v).all()]
    if bad:
        raise ValueError(f"{path}: arrays {bad} hold NaN or inf")
    return out


def _sample(args):
    cfg, params = load_policy(args.checkpoint, **_infer_kw(args))
    inputs = load_sample_inputs(args.inputs, cfg)
    try:
        from jaxnav.sampler import replay_pointgoal
    except ImportError as e:
        raise ValueError(f"jaxnav.sampler.replay_pointgoal is unavailable: {e}") from None
    result = replay_pointgoal(cfg, params, *(inputs[k] for k in SAMPLE_INPUTS))
    np.savez(args.out, trajectories=np.asarray(result["trajectories"]), critic=np.asarray(result["critic"]))
    print(f"wrote {args.out}")


def _add_infer_options(p: argparse.ArgumentParser):
    g = p.add_argument_group("architecture not stored in shapes (for torch checkpoints)")
    g.add_argument("--image-size", type=int, help="input size (default: derived assuming 16 queries per frame)")
    g.add_argument("--queries-per-frame", type=int, help="memory queries per frame (default 16 unless --image-size)")
    g.add_argument("--heads", type=int, default=8, help="decoder attention heads (default 8)")
    g.add_argument("--vit-heads", type=int, default=6, help="ViT attention heads (default 6)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m checkpoints_port", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser("inspect", help="print the inferred config, tensor counts and problems")
    p.add_argument("ckpt")
    _add_infer_options(p)
    p.set_defaults(func=_inspect)
    p = sub.add_parser("convert", help="torch checkpoint -> converted directory (orbax params)")
    p.add_argument("ckpt")
    p.add_argument("out_dir")
    p.add_argument("--no-strict", action="store_true", help="carry unexpected keys as extras, allow missing ones, skip the NaN/inf and non-float weight checks")
    p.add_argument("--overwrite", action="store_true")
    _add_infer_options(p)
    p.set_defaults(func=_convert)
    p = sub.add_parser("export", help="converted directory -> torch checkpoint")
    p.add_argument("src_dir")
    p.add_argument("ckpt")
    p.set_defaults(func=_export)
    p = sub.add_parser("sample", help="replay point-goal sampling with given noise")
    p.add_argument("--checkpoint", required=True, help="torch checkpoint or converted directory")
    p.add_argument("--inputs", required=True, help="npz: goal, images, depths, init_noise, step_noise")
    p.add_argument("--out", required=True, help="npz to write: trajectories, critic")
    _add_infer_options(p)
    p.set_defaults(func=_sample)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    with input_errors():
        args.func(args)


if __name__ == "__main__":
    main()
