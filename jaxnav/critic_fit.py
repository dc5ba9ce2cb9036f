"""Re-fit a trained policy's critic head in closed form, everything else frozen.

NavDP's critic is linear in what ``critic_head`` reads (the token mean of the decoder's final
layernorm, ``NavDP.critic_features``), so with the decoder frozen the least-squares head for a
label is a ridge regression. ``refit`` draws the critic's training pairs (expert actions and a
perturbation of them, ``pretrain.critic_candidates``) from a pretraining dataset, labels them
from the true scene map and solves for the head. The diffusion policy is untouched: the sampled
trajectories do not change, only which candidate is picked and when the stop rule acts.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxnav import pretrain, pretrained, sampler
from jaxnav.config import PolicyConfig
from jaxnav.fileio import atomic_write_json

LABEL_FIELDS = ("perturb_scale", "clearance_weight", "collision_penalty", "collision_radius", "turns_in_place",
                "path_samples")


@dataclass(frozen=True)
class RefitConfig:
    samples: int = 4096  # observations drawn (with replacement); each gives an expert and a perturbed pair
    batch: int = 64
    ridge: float = 0.01  # weight on |w|^2, per row
    candidates: int = 0  # the policy's own sampled candidates per observation, added as rows
    seed: int = 0


def ridge_fit(x, y, ridge: float):
    """argmin_{w, b} sum (x w + b - y)^2 + ridge * N * |w|^2 (the intercept unpenalised);
    x [N, D], y [N] -> (w [D], b), in float64."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    mx, my = x.mean(0), y.mean()
    xc = x - mx
    w = np.linalg.solve(xc.T @ xc + ridge * len(x) * np.eye(x.shape[1]), xc.T @ (y - my))
    return w, my - mx @ w


def _make_rows(cfg: PolicyConfig, label_cfg: pretrain.PretrainConfig, rcfg: RefitConfig):
    """Jitted ``rows(params, batch, key, grids) -> (head inputs [B, C, D], labels [B, C])``: the
    expert and perturbed pair, then ``rcfg.candidates`` of the policy's own samples."""
    pcfg = label_cfg.replace(batch=rcfg.batch, seed=rcfg.seed)
    pair_rows = pretrain.make_critic_check(cfg, pcfg, features=True)

    @jax.jit
    def rows(params, batch, key, grids):
        feats, labels = pair_rows(params, batch, key, grids)
        if not rcfg.candidates:
            return feats, labels
        obs = pretrain._observation(batch, cfg)
        s = sampler.sample(params, cfg, obs, sampler.draw_noise(jax.random.fold_in(key, 1), cfg, rcfg.batch,
                                                                rcfg.candidates))
        static = pretrain.static_kv(params, cfg, obs, pcfg.precision)
        cand_feats = sampler.critic_features(params, cfg, s.actions, static, pcfg.precision)
        cand_labels = pretrain.label_trajectories(pcfg, pretrain.actions_to_trajectory(s.actions), batch["pose"],
                                                  batch["scene"], grids)
        return jnp.concatenate([feats, cand_feats], 1), jnp.concatenate([labels, cand_labels], 1)

    return rows


def pairs(params, cfg: PolicyConfig, data: dict, grids: dict, label_cfg: pretrain.PretrainConfig,
          rcfg: RefitConfig) -> tuple[np.ndarray, np.ndarray]:
    """Head inputs [N, C, D] and labels [N, C] of ``rcfg.samples`` drawn observations (C = 2 +
    ``rcfg.candidates``: expert, perturbed, the policy's own)."""
    rows = _make_rows(cfg, label_cfg, rcfg)
    dgrids = pretrain.device_grids(grids)
    feats, labels = [], []
    for step in tqdm(range(-(-rcfg.samples // rcfg.batch)), desc="critic features"):
        f, y = rows(params, pretrain.batch_at(data, step, rcfg.batch, rcfg.seed),
                    jax.random.fold_in(jax.random.key(rcfg.seed), step), dgrids)
        feats.append(np.asarray(f))
        labels.append(np.asarray(y))
    return np.concatenate(feats)[: rcfg.samples], np.concatenate(labels)[: rcfg.samples]


def refit(params, cfg: PolicyConfig, data: dict, grids: dict, label_cfg: pretrain.PretrainConfig,
          rcfg: RefitConfig = RefitConfig()) -> tuple[dict, dict]:
    """``(params with the re-fitted critic_head, facts)``; facts: the fit's rows and its critic
    MSE before and after on them."""
    feats, labels = pairs(params, cfg, data, grids, label_cfg, rcfg)
    x, y = feats.reshape(-1, feats.shape[-1]), labels.ravel()
    w, b = ridge_fit(x, y, rcfg.ridge)
    head = params["critic_head"]
    old = x @ np.asarray(head["kernel"], np.float64)[:, 0] + float(head["bias"][0])
    new_head = {"kernel": np.asarray(w[:, None], np.float32), "bias": np.asarray([b], np.float32)}
    facts = {"rows": int(len(y)), "mse_before": float(np.mean((old - y) ** 2)),
             "mse_after": float(np.mean((x @ w + b - y) ** 2)), "label_mean": float(y.mean()),
             "label_min": float(y.min())}
    return params | {"critic_head": new_head}, facts


def refit_policy(source: str, data_dir, out_dir, label_cfg: pretrain.PretrainConfig,
                 rcfg: RefitConfig = RefitConfig(), overwrite: bool = False) -> dict:
    """Write ``source`` with its critic head re-fitted on ``data_dir`` as a converted policy
    directory; its ``training.json`` is the source's (if any) with the new label and the fit."""
    from checkpoints_port.convert import save_converted
    from jaxnav.train import _base_policy

    source = pretrained.resolve(source)
    cfg, params = _base_policy(source)
    data, grids = pretrain.load_dataset(data_dir)
    new, facts = refit(params, cfg, data, grids, label_cfg, rcfg)
    save_converted(out_dir, cfg, jax.device_get(new), overwrite=overwrite)
    record_path = Path(source) / "training.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    label = {k: getattr(label_cfg, k) for k in LABEL_FIELDS}
    record["pretrain"] = record.get("pretrain", {}) | label
    record["critic_refit"] = {"source": source, "data": str(data_dir), "samples_in_data": int(len(data["scene"])),
                              **dataclasses.asdict(rcfg), "label": label, **facts}
    atomic_write_json(Path(out_dir) / "training.json", record)
    return record["critic_refit"]
