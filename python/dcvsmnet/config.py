"""Variants as data: which cost volumes, how many coupled decoder scales, the disparity range."""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass, fields

from .cost_volumes import COST_VOLUMES

MAX_COUPLING_SCALES = 3
DISPARITY_STRIDE = 32  # max_disp // 4 levels must pass the hourglass's three stride-2 stages


@dataclass(frozen=True)
class DCVSMNetConfig:
    """The architecture of one DCVSMNet variant.

    cost_volumes: one or two of "gwc", "gwc_subtract", "norm_correlation", "concat". With two, the
      first is the upper branch (`hourglass_1` in the authors' code) and the second the lower one,
      whose hourglass couples in the upper one's decoder scales; their costs are summed.
      With one (the paper's "single cost volume" ablation), that branch alone gives the cost:
      one volume, one hourglass, no coupling, no sum.
    coupling_scales: how many decoder scales of the lower branch are coupled, coarsest first
      (Table 2: 1 = first scale only, 3 = all); 0 is the paper's uncoupled "baseline".
      Default: 3 with two volumes, 0 with one.
    max_disp: disparity range at full resolution, a multiple of 32 (the volumes have max_disp // 4 levels).
    """

    cost_volumes: tuple[str, ...] = ("gwc", "norm_correlation")
    max_disp: int = 192
    coupling_scales: int | None = None

    def __post_init__(self) -> None:
        volumes = self.cost_volumes
        if isinstance(volumes, str):
            volumes = (volumes,)
        if not isinstance(volumes, (tuple, list)) or not all(isinstance(v, str) for v in volumes):
            raise ValueError(f"cost_volumes must be a name or a tuple / list of names, got {self.cost_volumes!r}")
        volumes = tuple(volumes)
        object.__setattr__(self, "cost_volumes", volumes)
        unknown = [v for v in volumes if v not in COST_VOLUMES]
        if unknown or len(volumes) not in (1, 2):
            raise ValueError(
                f"cost_volumes must name one or two of {list(COST_VOLUMES)}, got {list(volumes)}"
            )
        if len(set(volumes)) != len(volumes):  # the paper pairs two different volumes (Sec. 4.3)
            raise ValueError(f"cost_volumes must name two different volumes, got {list(volumes)}")
        if self.coupling_scales is None:
            object.__setattr__(self, "coupling_scales", MAX_COUPLING_SCALES if len(volumes) == 2 else 0)
        limit = MAX_COUPLING_SCALES if len(volumes) == 2 else 0
        if isinstance(self.coupling_scales, bool) or not isinstance(self.coupling_scales, int) \
                or not 0 <= self.coupling_scales <= limit:
            raise ValueError(
                f"coupling_scales must be an int in 0..{limit} for {len(volumes)} cost volume(s), "
                f"got {self.coupling_scales!r}"
            )
        if isinstance(self.max_disp, bool) or not isinstance(self.max_disp, numbers.Integral):
            raise ValueError(f"max_disp must be an int, got {type(self.max_disp).__name__} {self.max_disp!r}")
        object.__setattr__(self, "max_disp", int(self.max_disp))  # a numpy integer, as a plain int
        if self.max_disp <= 0 or self.max_disp % DISPARITY_STRIDE:
            raise ValueError(f"max_disp must be a positive multiple of {DISPARITY_STRIDE}, got {self.max_disp!r}")

    @property
    def name(self) -> str:
        """The variant's name in `VARIANTS`, else a description."""
        for name, config in VARIANTS.items():
            if config == self:
                return name
        text = "_and_".join(self.cost_volumes)
        if len(self.cost_volumes) == 2:
            text += f"_coupling_{self.coupling_scales}"
        return text if self.max_disp == 192 else f"{text}_maxdisp_{self.max_disp}"

    def to_dict(self) -> dict:
        return {**asdict(self), "cost_volumes": list(self.cost_volumes)}

    @classmethod
    def from_dict(cls, data: dict) -> "DCVSMNetConfig":
        if not isinstance(data, dict):
            raise ValueError(f"a config is a dict, got {type(data).__name__}")
        unknown = sorted(set(data) - {f.name for f in fields(cls)}, key=str)
        if unknown:
            raise ValueError(f"unknown config entries {unknown}; a config has {[f.name for f in fields(cls)]}")
        return cls(**data)


def _pair(first: str, second: str, coupling_scales: int = 3) -> DCVSMNetConfig:
    return DCVSMNetConfig((first, second), coupling_scales=coupling_scales)


# Table 1: the six pairs (first = upper branch, in the authors' order), then the ablations of Tables 1-2.
VARIANTS: dict[str, DCVSMNetConfig] = {
    "gwc_and_norm_correlation": _pair("gwc", "norm_correlation"),  # the paper's DCVSMNet
    "gwc_and_concat": _pair("gwc", "concat"),
    "gwc_and_gwc_subtract": _pair("gwc", "gwc_subtract"),
    "norm_correlation_and_concat": _pair("norm_correlation", "concat"),
    "gwc_subtract_and_norm_correlation": _pair("gwc_subtract", "norm_correlation"),
    "gwc_subtract_and_concat": _pair("gwc_subtract", "concat"),
    "baseline": _pair("gwc", "norm_correlation", coupling_scales=0),
    "single_gwc": DCVSMNetConfig(("gwc",)),
    "single_norm_correlation": DCVSMNetConfig(("norm_correlation",)),
    "gwc_and_norm_correlation_coupling_1": _pair("gwc", "norm_correlation", coupling_scales=1),
    "gwc_and_norm_correlation_coupling_2": _pair("gwc", "norm_correlation", coupling_scales=2),
}
AUTHORS_PAIRS = tuple(VARIANTS)[:6]  # the variants the authors' code (and checkpoints) define


def get_variant(variant: str | DCVSMNetConfig) -> DCVSMNetConfig:
    """A name from `VARIANTS` (the authors' spelling "gwc_substract" accepted) or a config -> config."""
    if isinstance(variant, DCVSMNetConfig):
        return variant
    name = str(variant).replace("substract", "subtract")
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
    return VARIANTS[name]


def check_max_disp_fits(max_disp: int, width: int, name: str = "max_disp", what: str = "the image width") -> None:
    """A max_disp above `width` (padded to the network's stride of 32) searches disparities that cannot
    occur, at a cost that grows with it: refused, unless it is at most the default (which runs on any
    image). Raises ValueError naming `name` (the option or argument) and `what` the width is."""
    DCVSMNetConfig(max_disp=max_disp)  # a multiple of 32 first
    padded = -(-width // 32) * 32
    if max_disp > max(padded, DCVSMNetConfig().max_disp):
        raise ValueError(f"{name} {max_disp} exceeds {what} ({width} px, {padded} padded): "
                         "no disparity can be that large")
