"""Training loop of the neural light model (:mod:`btfcompress.models.neural`).

Seeded (every batch is drawn from a generator seeded by ``(seed, epoch)``),
resumable (a checkpoint holds the decoder, latents, optimiser states, step and
log; resuming gives the same result as an uninterrupted run), with a progress
bar and a JSON-lines log. See :class:`training.config.NeuralTrainConfig` for
the three phases.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..atomic import atomic_file
from ..errors import BtfError
from ..models.neural import NeuralDecoder, rbf_width, storage_dtype
from ..progress import progress
from ..protocol import psnr_from_mse
from .config import NeuralTrainConfig, get_config
from .pca_init import joint_pca

__all__ = [
    "TrainResult",
    "fit_tables",
    "refine_latents",
    "resolve_config",
    "train_neural",
    "u8_grid",
]

CHECKPOINT = "checkpoint.pt"
LOG = "log.jsonl"


@dataclass
class TrainResult:
    """What :func:`train_neural` returns.

    Attributes
    ----------
    decoder : NeuralDecoder
        Weights already rounded to their storage dtype.
    latents : (T, k) torch.Tensor
        On the u8 grid of ``latent_lo`` / ``latent_hi``.
    latent_lo, latent_hi : (k,) torch.Tensor
    report : dict
        ``train_seconds`` (wall), ``train_cpu_seconds`` (all threads), ``steps``,
        ``psnr_db`` (working domain, training lights, clipped to [0, 1]),
        ``pca_psnr_db`` (PCA with u8 latents, same measure),
        ``resumed_from_step``.
    """

    decoder: NeuralDecoder
    latents: torch.Tensor
    latent_lo: torch.Tensor
    latent_hi: torch.Tensor
    report: dict[str, Any]


def u8_grid(latents: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``latents`` rounded onto ``lo + q (hi - lo) / 255``, ``q`` in 0..255.

    >>> u8_grid(torch.tensor([[0.3, 2.0]]), torch.zeros(2), torch.ones(2) * 255)
    tensor([[0., 2.]])
    """
    step = (hi - lo).clamp(min=1e-12) / 255
    return torch.round((latents - lo) / step).clamp(0, 255) * step + lo


def _fake_quant(latents: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Straight-through u8 quantiser: forward rounds, backward is the identity."""
    return latents + (u8_grid(latents, lo, hi) - latents).detach()


def fit_tables(
    decoder: NeuralDecoder,
    dirs: torch.Tensor,
    mean: torch.Tensor,
    eigvecs: torch.Tensor,
    *,
    ridge: float,
) -> None:
    """Set ``decoder.lin_coeffs`` so that its tables reproduce PCA's at ``dirs``.

    Least squares on the analytic features first, then a ridged RBF interpolant
    of what is left (nearly exact at the RBF centres).
    """
    channels, k, lights = decoder.channels, decoder.num_latents, dirs.shape[0]
    table = torch.cat(
        [mean.reshape(channels, lights, 1), eigvecs.reshape(channels, lights, k)], dim=2
    )  # (C, L, k+1)
    target = table.permute(1, 0, 2).reshape(lights, -1).to(torch.float64)
    feats = decoder.features(dirs).to(torch.float64)
    num_analytic = decoder.analytic.num_coeffs
    analytic = feats[:, :num_analytic]
    gram = analytic.T @ analytic
    coef_a = torch.linalg.solve(
        gram + 1e-9 * gram.diagonal().mean() * torch.eye(num_analytic, dtype=gram.dtype),
        analytic.T @ target,
    )
    parts = [coef_a]
    if feats.shape[1] > num_analytic:
        kernel = feats[:, num_analytic:]
        resid = target - analytic @ coef_a
        eye = torch.eye(kernel.shape[1], dtype=kernel.dtype)
        if kernel.shape[0] == kernel.shape[1]:  # centres are the lights: smoothing interpolant
            parts.append(torch.linalg.solve(kernel + ridge * eye, resid))
        else:
            parts.append(torch.linalg.solve(kernel.T @ kernel + ridge * eye, kernel.T @ resid))
    with torch.no_grad():
        decoder.lin_coeffs.copy_(torch.cat(parts).to(torch.float32))


def _psnr(mse: float) -> float:
    return psnr_from_mse(max(mse, 1e-20))  # capped at 200 dB: the log needs a number


def _mse_clipped(
    decoder: NeuralDecoder,
    latents: torch.Tensor,
    dirs: torch.Tensor,
    values: torch.Tensor,
    *,
    chunk: int = 4096,
) -> float:
    total = 0.0
    with torch.no_grad():
        tables = decoder.linear_tables(dirs)
        for i in range(0, latents.shape[0], chunk):
            pred = decoder(latents[i : i + chunk], dirs, tables=tables).clamp(0.0, 1.0)
            total += float((pred - values[i : i + chunk]).double().square().sum())
    return total / max(values.numel(), 1)


def _lr_factor(step: int, start: int, length: int) -> float:
    """Cosine decay from 1 to 0.05 over a phase, with a short warm-up."""
    t = (step - start) / max(length, 1)
    warm = min(1.0, (step - start + 1) / max(1, min(100, length // 10 + 1)))
    return warm * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(max(t, 0.0), 1.0))))


def _batch(seed: int, step: int, num_texels: int, batch: int) -> torch.Tensor:
    per_epoch = max(1, num_texels // batch)
    epoch, j = divmod(step, per_epoch)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    perm = torch.randperm(num_texels, generator=gen)
    return perm[j * batch : (j + 1) * batch]


def _round_to(decoder: NeuralDecoder, dtype: torch.dtype) -> None:
    """Round every decoder tensor to its storage dtype (see ``storage_dtype``)."""
    with torch.no_grad():
        for name, t in decoder.state_dict(keep_vars=True).items():
            t.copy_(t.to(storage_dtype(name, dtype)).to(torch.float32))


def resolve_config(
    config: NeuralTrainConfig | str = "default", **options: Any
) -> NeuralTrainConfig:
    """``config`` (a configuration or a registered name) with ``options`` replaced."""
    if isinstance(config, str):
        return get_config(config, **options)
    return config.with_options(**options)


def train_neural(
    dirs: torch.Tensor,
    values: torch.Tensor,
    *,
    num_latents: int,
    weights_dtype: torch.dtype = torch.float16,
    config: NeuralTrainConfig | str = "default",
    **options: Any,
) -> TrainResult:
    """Train latents and a decoder for ``values`` ``(T, C, L)`` (working domain) at ``dirs``.

    Parameters
    ----------
    dirs : (L, 3) torch.Tensor
        Training light directions.
    values : (T, C, L) torch.Tensor
        Working-domain values (what the decoder must output).
    num_latents : int
        k.
    weights_dtype : torch.dtype
        The decoder is rounded to it at the end (its storage dtype).
    config : NeuralTrainConfig or str
        A configuration or the name of one in :data:`training.config.CONFIGS`;
        ``options`` replace its fields (``seed``, ``residual_steps``, ``checkpoint_dir``, ...).
    """
    cfg = resolve_config(config, **options)
    if values.ndim != 3 or values.shape[2] != dirs.shape[0]:
        raise BtfError(
            f"training values: expected (T, C, {dirs.shape[0]}), got {tuple(values.shape)}"
        )
    if values.shape[0] < cfg.batch_texels:
        cfg = cfg.with_options(batch_texels=int(values.shape[0]))
    threads_before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(
            dirs.to(torch.float32), values.to(torch.float32), num_latents, weights_dtype, cfg
        )
    finally:
        torch.set_num_threads(threads_before)


def _train(
    dirs: torch.Tensor,
    values: torch.Tensor,
    k: int,
    weights_dtype: torch.dtype,
    cfg: NeuralTrainConfig,
) -> TrainResult:
    t_start, cpu_start = time.perf_counter(), time.process_time()
    torch.manual_seed(cfg.seed)
    num_texels, channels, _ = values.shape
    mean, eigvecs, pca_latents = joint_pca(values, k)
    centres = dirs if cfg.rbf else torch.zeros(0, 3)
    decoder = NeuralDecoder(
        channels=channels,
        num_latents=k,
        centres=centres,
        order=cfg.order,
        hidden=cfg.hidden,
        width=rbf_width(dirs),
    )
    decoder.latent_scale.copy_(pca_latents.std(dim=0).clamp(min=1e-6).to(torch.float32))
    fit_tables(decoder, dirs, mean, eigvecs, ridge=cfg.rbf_ridge)
    init_lo = pca_latents.min(dim=0).values.to(torch.float32)
    init_hi = pca_latents.max(dim=0).values.to(torch.float32)
    latents = torch.nn.Embedding(num_texels, k, sparse=True)
    with torch.no_grad():
        latents.weight.copy_(pca_latents.to(torch.float32))
    pca_mse = _mse_clipped(
        decoder, u8_grid(latents.weight.detach(), init_lo, init_hi), dirs, values
    )

    dec_params = [p for n, p in decoder.named_parameters() if n != "lin_coeffs"]
    opt = torch.optim.Adam(
        [
            {"params": dec_params, "lr": cfg.lr},
            {"params": [decoder.lin_coeffs], "lr": cfg.lr_tables},
        ]
    )
    opt_latents = torch.optim.SparseAdam(list(latents.parameters()), lr=cfg.lr_latents)
    base_lrs = [cfg.lr, cfg.lr_tables]
    lo, hi = init_lo.clone(), init_hi.clone()
    step, log, resumed_from = 0, [], None
    ckpt_dir = Path(cfg.checkpoint_dir) if cfg.checkpoint_dir else None
    if ckpt_dir is not None:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        path = ckpt_dir / CHECKPOINT
        if path.exists():
            ck = torch.load(path, weights_only=False)
            if ck["identity"] != cfg.identity() or ck["shape"] != list(values.shape):
                raise BtfError(
                    f"{path}: checkpoint of another configuration or data; "
                    f"use another checkpoint_dir or delete it"
                )
            decoder.load_state_dict(ck["decoder"])
            latents.load_state_dict(ck["latents"])
            opt.load_state_dict(ck["opt"])
            opt_latents.load_state_dict(ck["opt_latents"])
            lo, hi, step, log = ck["lo"], ck["hi"], ck["step"], ck["log"]
            resumed_from = step

    r_end = cfg.residual_steps
    j_end = r_end + cfg.joint_steps
    total = cfg.total_steps
    target_all = values.permute(0, 2, 1).contiguous()  # (T, L, C): the MLP's layout
    running, count = 0.0, 0
    bar = progress(range(step, total), desc="training neural", total=total - step, quiet=cfg.quiet)
    for s in bar:
        if s == j_end and cfg.quantized_steps and not _is_final_grid(log):
            # Phase 3 starts: the final grid spans the learned latents exactly, so the
            # codec's own per-plane min/max quantiser reproduces it.
            w = latents.weight.detach()
            lo, hi = w.min(dim=0).values.clone(), w.max(dim=0).values.clone()
            with torch.no_grad():
                latents.weight.copy_(u8_grid(w, lo, hi))
            log.append({"step": s, "event": "final_grid"})
        phase = 0 if s < r_end else (1 if s < j_end else 2)
        start, length = ((0, r_end), (r_end, cfg.joint_steps), (j_end, cfg.quantized_steps))[phase]
        factor = _lr_factor(s, start, length)
        for group, base in zip(opt.param_groups, base_lrs):
            group["lr"] = base * factor
        opt_latents.param_groups[0]["lr"] = cfg.lr_latents * factor
        idx = _batch(cfg.seed, s, num_texels, cfg.batch_texels)
        z = latents(idx)
        if phase == 0:
            z = z.detach()
        elif phase == 1:
            z = _fake_quant(z, lo, hi)
        else:
            z = z.detach()
        pred = decoder.forward_lights_last(z, dirs)
        loss = (pred - target_all[idx]).square().mean()
        opt.zero_grad(set_to_none=True)
        opt_latents.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if phase == 1:
            opt_latents.step()
        running += float(loss.detach())
        count += 1
        done = s + 1
        if done % cfg.log_every == 0 or done == total:
            log.append(
                {
                    "step": done,
                    "phase": ("residual", "joint", "quantized")[phase],
                    "loss": running / count,
                    "psnr_db": _psnr(running / count),
                    "seconds": time.perf_counter() - t_start,
                }
            )
            running, count = 0.0, 0
        if ckpt_dir is not None and (done % cfg.checkpoint_every == 0 or done == total):
            _save(
                ckpt_dir, cfg, values.shape, decoder, latents, opt, opt_latents, lo, hi, done, log
            )
    if not cfg.quantized_steps or total == 0:
        w = latents.weight.detach()
        if not _is_final_grid(log):
            lo, hi = w.min(dim=0).values.clone(), w.max(dim=0).values.clone()
    final_latents = u8_grid(latents.weight.detach(), lo, hi)
    _round_to(decoder, weights_dtype)
    decoder.eval()
    mse = _mse_clipped(decoder, final_latents, dirs, values)
    seconds = time.perf_counter() - t_start
    report = {
        "train_seconds": seconds,
        "train_cpu_seconds": time.process_time() - cpu_start,
        "steps": total,
        "psnr_db": _psnr(mse),
        "pca_psnr_db": _psnr(pca_mse),
        "resumed_from_step": resumed_from,
        "config": cfg.identity(),
    }
    if ckpt_dir is not None:
        with atomic_file(ckpt_dir / "report.json") as tmp:
            tmp.write_text(json.dumps(report, indent=1))
    return TrainResult(decoder, final_latents, lo, hi, report)


def _is_final_grid(log: list[dict]) -> bool:
    return any(entry.get("event") == "final_grid" for entry in log)


def _save(
    ckpt_dir: Path,
    cfg: NeuralTrainConfig,
    shape,
    decoder,
    latents,
    opt,
    opt_latents,
    lo,
    hi,
    step: int,
    log: list[dict],
) -> None:
    state = {
        "identity": cfg.identity(),
        "shape": list(shape),
        "decoder": decoder.state_dict(),
        "latents": latents.state_dict(),
        "opt": opt.state_dict(),
        "opt_latents": opt_latents.state_dict(),
        "lo": lo,
        "hi": hi,
        "step": step,
        "log": log,
    }
    with atomic_file(ckpt_dir / CHECKPOINT) as tmp:
        torch.save(state, tmp)
    with atomic_file(ckpt_dir / LOG) as tmp:
        tmp.write_text("".join(json.dumps(entry) + "\n" for entry in log))


def refine_latents(
    decoder: NeuralDecoder,
    dirs: torch.Tensor,
    values: torch.Tensor,
    init: torch.Tensor,
    *,
    steps: int,
    lo: torch.Tensor,
    hi: torch.Tensor,
    chunk: int = 2048,
    lr: float = 1e-2,
    threads: int | None = None,
    quiet: bool | None = None,
) -> torch.Tensor:
    """Latents for new texels: ``steps`` Adam steps from ``init`` against the frozen decoder.

    Parameters
    ----------
    values : (T, C, L) torch.Tensor
        Working-domain values at ``dirs``.
    init : (T, k) torch.Tensor
        Starting latents (e.g. the linear part's least squares).
    """
    out = []
    threads_before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    for p in decoder.parameters():
        p.requires_grad_(False)
    try:
        tables = decoder.linear_tables(dirs).detach()
        for i in progress(
            range(0, init.shape[0], chunk),
            desc="encoding neural",
            total=-(-init.shape[0] // chunk),
            quiet=quiet,
        ):
            z = init[i : i + chunk].clone().clamp(lo, hi).requires_grad_(True)
            opt = torch.optim.Adam([z], lr=lr)
            target = values[i : i + chunk].to(torch.float32)
            for _ in range(steps):
                loss = (
                    (decoder(_fake_quant(z, lo, hi), dirs, tables=tables) - target).square().sum()
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            out.append(z.detach())
    finally:
        torch.set_num_threads(threads_before)
        for p in decoder.parameters():
            p.requires_grad_(True)
    return torch.cat(out) if out else init.clone()
