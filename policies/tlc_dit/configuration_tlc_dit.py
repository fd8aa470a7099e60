"""Configuration of TLC-DiT: LeRobot's Multitask DiT plus a task-aligned local visual condition.

Registered with LeRobot as policy type `tlc_dit`; the installed plugin `lerobot_policy_tlc_dit` imports it when
LeRobot starts, so `lerobot-train --policy.type=tlc_dit ...` trains it.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.multi_task_dit.configuration_multi_task_dit import MultiTaskDiTConfig

__all__ = ["ABLATIONS", "TLCDiTConfig"]

# The paper's full model and its five ablations (Table I, rows b-f), as the three switches of the local branch.
ABLATIONS: dict[str, dict[str, bool]] = {
    "tlc_dit": {"use_film": True, "use_coordconv": True, "use_cnn_adapter": True},
    "tlc_dit_no_coordconv": {"use_film": True, "use_coordconv": False, "use_cnn_adapter": True},  # (b)
    "tlc_dit_no_adapter": {"use_film": True, "use_coordconv": True, "use_cnn_adapter": False},  # (c)
    "tlc_dit_no_film_no_cnn": {"use_film": False, "use_coordconv": True, "use_cnn_adapter": False},  # (d)
    "tlc_dit_no_film": {"use_film": False, "use_coordconv": True, "use_cnn_adapter": True},  # (e)
    "tlc_dit_no_film_no_coord": {"use_film": False, "use_coordconv": False, "use_cnn_adapter": True},  # (f)
}


def ablation_name(use_film: bool, use_coordconv: bool, use_cnn_adapter: bool) -> str | None:
    """The registry name of a switch setting, or None for a combination the paper did not study."""
    flags = {"use_film": use_film, "use_coordconv": use_coordconv, "use_cnn_adapter": use_cnn_adapter}
    return next((name for name, setting in ABLATIONS.items() if setting == flags), None)


@PreTrainedConfig.register_subclass("tlc_dit")
@dataclass
class TLCDiTConfig(MultiTaskDiTConfig):
    """TLC-DiT: Multitask DiT whose conditioning also carries a local feature map per camera.

    Every Multitask DiT field keeps its meaning (global CLIP CLS per view, CLIP text, state, timestep, the
    diffusion objective and sampler, the 0.1 learning-rate multiplier of the CLIP vision encoder). Per camera
    and observation step, the local branch computes

        F = DINOv2(image)                      frozen ViT-S/14 patch features, C x h x w
        F~ = gamma(e_l) * F + beta(e_l)        FiLM from the frozen CLIP text embedding (same for all views)
        M = Conv1x1(ReLU(BN(Conv3x3([F~; X; Y]))))   CoordConv maps X, Y in [-1, 1], then the CNN adapter
        z_loc = Linear(flatten(M))             appended to the Multitask DiT conditioning vector

    The three switches give the paper's ablations; each keeps every other part of the branch:

    - `use_film=False`: F~ = F, the local map does not depend on the instruction.
    - `use_coordconv=False`: no X, Y maps are concatenated (the adapter sees only F~).
    - `use_cnn_adapter=False`: M = [F~; X; Y] (or F~ without CoordConv), flattened and projected directly.

    (b) tlc_dit_no_coordconv keeps FiLM and the adapter; (c) tlc_dit_no_adapter keeps FiLM and CoordConv;
    (d) tlc_dit_no_film_no_cnn keeps only CoordConv; (e) tlc_dit_no_film keeps CoordConv and the adapter;
    (f) tlc_dit_no_film_no_coord keeps only the adapter. DINOv2, the projection to z_loc and the DiT are in
    all of them.

    Defaults follow the paper: DiT width 512, 6 blocks, 8 heads, dropout 0.1, timestep embedding 256, RoPE base
    1e4, 2 observation steps, horizon 16, 8 executed steps, 224x224 images.
    """

    # The paper's LIBERO schedule (Multitask DiT's own defaults are 32 / 24).
    horizon: int = 16  # actions predicted per chunk
    n_action_steps: int = 8  # actions executed before replanning

    # Local branch
    local_encoder_name: str = "facebook/dinov2-small"  # frozen DINOv2 ViT-S/14 (transformers Dinov2Model)
    local_image_size: int = 224  # DINOv2 input side; a multiple of its patch size (16 x 16 patches at 224)
    use_film: bool = True  # FiLM of the patch features by the instruction
    use_coordconv: bool = True  # concatenate x, y coordinate maps before the adapter
    use_cnn_adapter: bool = True  # Conv3x3 -> BN -> ReLU -> Conv1x1 on the (modulated) patch features
    film_hidden_dim: int = 512  # hidden width of the MLP predicting gamma and beta
    adapter_hidden_dim: int = 128  # channels after the 3x3 convolution
    adapter_out_dim: int = 32  # channels of the local map M
    local_condition_dim: int = 192  # size of z_loc per camera and step (192: the paper's 0.29B in all)

    def __post_init__(self) -> None:
        super().__post_init__()
        sizes = ("local_image_size", "film_hidden_dim", "adapter_hidden_dim", "adapter_out_dim", "local_condition_dim")
        for name in sizes:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.local_encoder_name:
            raise ValueError("local_encoder_name must name a DINOv2 model (hub id or local folder), got ''")

    def validate_features(self) -> None:
        super().validate_features()
        if not self.image_features:
            raise ValueError("TLC-DiT needs at least one camera image feature, got none")

    @property
    def ablation(self) -> str | None:
        """The registry name of this switch setting (`tlc_dit` for the full model)."""
        return ablation_name(self.use_film, self.use_coordconv, self.use_cnn_adapter)
