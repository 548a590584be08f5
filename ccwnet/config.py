"""The settings of one CCW-Net run (`TrainConfig`): architecture, optimisation, alignment."""

from __future__ import annotations

from typing import Annotated, Literal

from annotated_types import Ge, Gt, Interval

from fieldrules import Free, NonEmpty, settings

__all__ = ["HEADS", "KEEP", "TrainConfig", "checkpoint_name"]

HEADS = ("cbm", "capsule", "attention")
"""The policy heads CCW-Net wraps a latent with (appendix F)."""
KEEP = ("last", "best")
"""The values of TrainConfig.keep."""


def checkpoint_name(epochs_done: int) -> str:
    """The file name of a run's checkpoint after this many epochs."""
    return f"epoch{epochs_done:03d}.pt"


@settings
class TrainConfig:
    """One CCW-Net run: a fieldrules settings class, each field's rule in its annotation.

    Args:
        every field below, by name (defaults: the library's; the pipeline's profiles set
        theirs in pipeline/profiles.py).

    Raises:
        ValueError: a value its field's rule refuses (one line naming field, value and rule),
            warm-up epochs not below epochs, or a pool smaller than the Monte Carlo samples.
    """

    head: Literal[HEADS] = "cbm"
    """cbm, capsule or attention."""
    concept_dim: Annotated[int, Ge(1)] = 8
    """Width d of each concept vector."""
    hidden: NonEmpty[Annotated[int, Ge(1)]] = (64,)
    """Hidden widths of the concept module h."""
    capsules: Annotated[int, Ge(1)] = 2
    """Action capsules K of the capsule head."""
    routing_iters: Annotated[int, Ge(1)] = 3
    """Dynamic-routing iterations of the capsule head."""
    logit_scale: Annotated[float, Gt(0)] = 1.0
    """Factor from a pair's block means of s to its concept logits (cbm and attention heads):
    see CCWNet.concept_loss."""
    epochs: Annotated[int, Ge(1)] = 20
    """Training epochs."""
    warmup_epochs: Annotated[int, Ge(0)] = 10
    """Epochs with lambda_align = 0 before alignment starts."""
    batch_size: Annotated[int, Ge(1)] = 256
    """Minibatch size."""
    learning_rate: Annotated[float, Gt(0)] = 1e-3
    """Adam step size."""
    lambda_cls: Annotated[float, Ge(0)] = 1.0
    """Weight of the concept loss."""
    lambda_align: Annotated[float, Ge(0)] = 0.05
    """Weight of the alignment loss after warm-up (0 = the baseline regime)."""
    samples: Annotated[int, Ge(1)] = 8
    """Monte Carlo draws S per interventional estimate."""
    pool_size: Annotated[int, Ge(1)] = 32
    """Donors matched once per query and pair, from which each refresh takes its S draws."""
    caliper: Annotated[float, Gt(0)] = 1.5
    """Caliper delta on the standardised distance."""
    tau: Annotated[float, Gt(0)] = 0.25
    """Kernel bandwidth."""
    refresh_fraction: Annotated[float, Interval(gt=0, le=1)] = 0.1
    """Partial replacement p per epoch: the reference model, a lagged copy whose concept vectors
    (of every reference and query row) and decoder give every target, moves a share p of the
    way to the current weights (Polyak averaging), so that targets stay consistent and move
    slowly."""
    grad_clip: Annotated[float, Ge(0)] = 0.0
    """Largest gradient norm of a step, each member's own (clipped above it); 0 = no clipping."""
    val_rows: Annotated[int, Ge(0)] = 0
    """Validation rows the per-epoch alignment is estimated on: a random subset, the same for
    every member whatever its seed (MSE and accuracy always use every row); 0 = all."""
    baseline_alignment_every: Annotated[int, Ge(1)] = 1
    """Aligning epochs between validation alignment estimates of the members with lambda_align
    = 0 (the causal members estimate theirs every epoch): a baseline selects by MSE alone, so
    its alignment only draws its curve, and is always estimated on its last and its kept
    epoch."""
    keep: Literal[KEEP] = "last"
    """Which epoch's weights the run ends with: `last`, the final epoch's, or `best`, those of
    the aligning epoch with the lowest validation imitation MSE + lambda_align x alignment loss
    (the concept loss left out: why, in docs/definitions.md)."""
    checkpoint_every: Annotated[int, Ge(1)] = 5
    """Save a checkpoint every this many epochs (and at the end)."""
    seed: Annotated[int, Ge(0)] = 0
    """Seed of initialisation, minibatch order and Monte Carlo draws (the trainer's own
    generators: torch's global one is never touched). Members of one seed share their
    minibatch order, so that a seed's baseline and causal runs stay paired."""
    device: Annotated[str, Free()] = "cpu"
    """torch device of the model, the data and every tensor the trainer makes."""
    compile: bool = False
    """Compile each whole training step (loss, gradients, per-member clipping, Adam's update)
    with torch.compile (a C++ compiler on the CPU): the head's ~100 small tensor operations and
    the update's ~50 fused into a few loops, for a minute or two of compiling per head with a
    cold cache (cached on disk across runs): worth it for long runs (docs/results.md,
    "Measured design choices"). Rounding differs from the eager step's (~1e-7 per step)."""
    chunk_rows: Annotated[int, Ge(1)] = 8192
    """Rows per pass of the per-epoch estimates (targets, validation); each pass holds about
    members x chunk_rows x samples x the head's block features, so this bounds their memory."""

    def saves_checkpoint(self, epochs_done: int) -> bool:
        """Whether a run saves a checkpoint when it has trained this many epochs."""
        return epochs_done % self.checkpoint_every == 0 or epochs_done == self.epochs

    @property
    def checkpoint_epochs(self) -> tuple[int, ...]:
        """The epochs (counted from 1) after which a run saves a checkpoint."""
        return tuple(e for e in range(1, self.epochs + 1) if self.saves_checkpoint(e))

    def __post_init__(self) -> None:
        if not self.warmup_epochs < self.epochs:
            raise ValueError("need 0 <= warmup_epochs < epochs (alignment must start)")
        if self.pool_size < self.samples:
            raise ValueError("pool_size must be at least samples")
