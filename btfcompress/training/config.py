"""Frozen training configurations of the learned bases, with a small registry."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ..errors import BtfError

__all__ = ["CONFIGS", "NeuralTrainConfig", "get_config"]


@dataclass(frozen=True)
class NeuralTrainConfig:
    """How :func:`training.neural.train_neural` trains a neural light model.

    Three phases on batches of ``batch_texels`` texels x all training lights:

    1. ``residual_steps``: latents fixed at the joint-RGB PCA projection; the decoder
       (residual MLP and the extended eigenvectors) trains.
    2. ``joint_steps``: latents train too, through a straight-through u8 quantiser.
    3. ``quantized_steps``: latents rounded onto their final u8 grid and frozen; the
       decoder is fine-tuned for them, then rounded to its storage dtype.

    The defaults meet the RealRTI item3 targets within 15 minutes on a 2-core CPU.

    >>> NeuralTrainConfig().total_steps
    1000
    """

    seed: int = 0
    hidden: int = 64
    order: int = 1
    rbf: bool = True
    rbf_ridge: float = 1e-4
    batch_texels: int = 256
    residual_steps: int = 150
    joint_steps: int = 650
    quantized_steps: int = 200
    lr: float = 2e-3
    lr_tables: float = 2e-4
    lr_latents: float = 1e-2
    checkpoint_dir: str | None = None
    checkpoint_every: int = 100
    log_every: int = 100
    encode_steps: int = 30
    threads: int | None = None
    quiet: bool | None = None

    @property
    def total_steps(self) -> int:
        return self.residual_steps + self.joint_steps + self.quantized_steps

    def with_options(self, **options: Any) -> NeuralTrainConfig:
        """A copy with ``options`` replaced; unknown names are a :class:`BtfError`."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise BtfError(
                f"neural training options: unknown {', '.join(unknown)}; "
                f"expected some of: {', '.join(sorted(known))}"
            )
        return replace(self, **options)

    def identity(self) -> dict[str, Any]:
        """The fields that decide the result (what a checkpoint must match)."""
        skip = {
            "checkpoint_dir",
            "checkpoint_every",
            "log_every",
            "quiet",
            "threads",
            "encode_steps",
        }
        return {k: v for k, v in asdict(self).items() if k not in skip}


#: Named configurations: ``"default"`` for real captures (within 15 minutes on 2 busy
#: cores), ``"long"`` for more accuracy, ``"tiny"`` for tests.
CONFIGS: dict[str, NeuralTrainConfig] = {
    "default": NeuralTrainConfig(),
    # 2.6x the steps: about 37 dB on item3 (3200 steps measured), for an idle machine.
    "long": NeuralTrainConfig(residual_steps=400, joint_steps=1600, quantized_steps=600),
    "tiny": NeuralTrainConfig(
        hidden=16,
        batch_texels=32,
        residual_steps=6,
        joint_steps=6,
        quantized_steps=4,
        checkpoint_every=4,
        log_every=2,
        encode_steps=5,
        threads=1,
    ),
}


def get_config(name: str = "default", **options: Any) -> NeuralTrainConfig:
    """The registered configuration ``name`` with ``options`` replaced."""
    if name not in CONFIGS:
        raise BtfError(
            f"neural training config: unknown {name!r}; expected one of: "
            f"{', '.join(sorted(CONFIGS))}"
        )
    return CONFIGS[name].with_options(**options)
