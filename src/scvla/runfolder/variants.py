"""The names of Stage II's reward variants, defined once (run folders, result files, report rows, Fig. 6).

    full                  the paper's reward: eta(p_hat) w_guide r_guide + r_env - c
    no_guidance           r_env - c (Fig. 6: "w/o guidance reward")
    constant_eta          eta = 1 (Fig. 6: "constant guidance weight")
    ...+sparse            with ManiSkill's sparse r_env instead of normalized_dense
"""

from __future__ import annotations

FULL, NO_GUIDANCE, CONSTANT_ETA = "full", "no_guidance", "constant_eta"
# Fig. 6's two ablations as train-residual flags (the paper's "w/o guidance" uses the sparse env reward).
FIG6_VARIANTS: dict[str, list[str]] = {
    f"{NO_GUIDANCE}+sparse": ["--no-use-guidance", "--r-env", "sparse"],
    CONSTANT_ETA: ["--eta", "constant"],
}
# The guidance reward's geometry (`scvla.train.residual.guidance_of`); "step" is the reference code's, and the
# geometry a run recorded before the option existed trained with.
GUIDE_ORIGINS = ("step", "chunk", "heading")
REFERENCE_GUIDANCE = "step"
DEFAULT_GUIDANCE = "step"


def trained_guidance(recipe: str | None, guide_origin: str | None) -> str:
    """The geometry a run trains with: the 'paper' recipe keeps the reference code's; unrecorded: the reference."""
    return REFERENCE_GUIDANCE if recipe == "paper" else (guide_origin or REFERENCE_GUIDANCE)
LABELS = {FULL: "SC-VLA (OAR)", f"{NO_GUIDANCE}+sparse": "w/o guidance reward (sparse r_env)",
          NO_GUIDANCE: "w/o guidance reward", CONSTANT_ETA: "constant guidance weight"}


def reward_variant(use_guidance: bool = True, eta: str = "reference", r_env: str = "normalized_dense") -> str:
    name = NO_GUIDANCE if not use_guidance else (CONSTANT_ETA if eta == "constant" else
                                                 FULL if eta == "reference" else f"eta_{eta}")
    return name + (f"+{r_env}" if r_env != "normalized_dense" else "")


def variant_of(train_cfg: dict) -> str:
    """The variant of a recorded `TrainResidualConfig` (entries it lacks: their defaults)."""
    return reward_variant(train_cfg.get("use_guidance", True), train_cfg.get("eta", "reference"),
                          train_cfg.get("r_env", "normalized_dense"))


def file_name(variant: str) -> str:
    """The variant as it appears in file and folder names (no '+')."""
    return variant.replace("+", "_")
