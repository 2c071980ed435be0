"""The one configuration of the base policy, and its presets.

`paper` reproduces the paper's model (appendix A, table 4); `small` is the same
architecture sized to train on two CPU cores and is the default everywhere on CPU.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass


@dataclass
class PolicyConfig:
    # spatial encoder: CLIP ViT, shared by the two camera views
    image_size: int = 128
    patch_size: int = 16  # the token grid's stride in pixels (CLIP's patch convolution, or the conv stem's)
    vision_stem: str = "patch"  # "patch": CLIP's patch convolution; "conv": a small convolutional stem
    vision_pool: str = "cls"    # "cls": the class token (CLIP); "cls+keypoints": plus spatial-softmax keypoints
    keypoints: int = 32         # keypoints per view for "cls+keypoints"
    # where "cls+keypoints" finds them: "tokens", the transformer's output grid (image_size / patch_size
    # a side); "stem", the conv stem's stride-8 feature map (4x finer a side at patch_size 32), so a
    # keypoint can say where the bowl is to within a few pixels rather than a quarter of the view
    keypoint_source: str = "tokens"
    vision_width: int = 768
    vision_layers: int = 12
    vision_heads: int = 12
    # instruction encoder: CLIP text transformer
    vocab_size: int = 49408
    text_context: int = 77
    text_width: int = 512
    text_layers: int = 12
    text_heads: int = 8
    embed_dim: int = 512  # CLIP's joint image/text projection width
    # centre the task embedding on the pretraining instructions' mean and scale it by their spread
    # (buffers of the base). A text tower trained from scratch maps one suite's instructions to
    # embeddings that differ by 0.2-0.4%, so through FiLM the instruction moved no action
    task_standardise: bool = False
    # low-dimensional state encoder (learned from scratch)
    state_dim: int = 9  # joint states 7 + gripper states 2
    state_width: int = 64
    # which state the policy reads: "all" (joints + gripper, and the flange pose with state_fk) or
    # "gripper" (the two finger positions, standardised). With the arm's joints in the state history
    # the policy copied its own recent motion and did not look (results/learning/ABLATIONS.md)
    state_inputs: str = "all"
    state_fk: bool = False  # append the Panda's flange pose (policy/kinematics.py) to the state features
    # with state_fk: the flange's rotation matrix too. Its entries barely vary in the demos (std down to
    # 0.001), so standardised they went 5.6 std out of range when the hand tilted a little closed loop
    fk_rotation: bool = True
    # training only (like dropout): Gaussian noise, in standard deviations of each state feature, added to
    # the standardised state at every step. Without it the policy read its own recent motion from the
    # state history and ignored images and instruction (actions moved 0.004 when every frame was replaced)
    state_noise: float = 0.0
    # training only (modality dropout): the probability that an item's whole state window is
    # replaced by the training data's mean state, so that on those items the camera frames alone
    # must say where the hand and the objects are (the policy always sees the state when it acts)
    state_dropout: float = 0.0
    # FiLM fusion: task embedding -> (gamma, beta) for image and state features
    film_layers: int = 2
    film_hidden: int = 64
    # temporal decoder: GPT-2
    n_embd: int = 544
    n_layer: int = 6
    n_head: int = 8
    context: int = 8  # time steps the decoder sees
    dropout: float = 0.15
    # GMM action head
    head_hidden: int = 560
    head_layers: int = 2
    gmm_modes: int = 5
    min_std: float = 1e-4
    aux_l1: float = 0.0  # weight of an L1 term on the acted mode's mean, added to the NLL (0: the paper's loss)
    # training only: a second head on the decoder's output predicts the next `future_steps` actions
    # (L1, weight `future_weight`); the policy still acts from the GMM. The next action is
    # predictable from the hand's own recent motion, the rest of the approach is not: where it
    # slows down and closes depends on where the bowl is, so the image features must carry it
    future_steps: int = 0
    future_weight: float = 1.0
    # training only: a head on each frame's image features alone (no state, no history) predicts
    # where the hand will be when the gripper next closes and next opens (flange positions from
    # the demo's own joint states, in decimetres; L1, this weight). The images must then carry
    # where the grasp and the release happen: with the state beside them they never had to
    waypoint_weight: float = 0.0
    action_dim: int = 7
    n_views: int = 2  # agentview, eye-in-hand

    def __post_init__(self) -> None:
        problems = []
        if self.image_size % self.patch_size:
            problems.append(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        for name, width, heads in (("vision", self.vision_width, self.vision_heads),
                                   ("text", self.text_width, self.text_heads),
                                   ("decoder", self.n_embd, self.n_head)):
            if width % heads:
                problems.append(f"{name} width {width} is not divisible by its {heads} heads")
        if self.vision_stem not in ("patch", "conv"):
            problems.append(f"vision_stem must be 'patch' or 'conv', got {self.vision_stem!r}")
        elif self.vision_stem == "conv" and (self.patch_size < 4 or self.patch_size & (self.patch_size - 1)):
            problems.append(f"the conv stem needs a power-of-two patch_size >= 4, got {self.patch_size}")
        if self.vision_pool not in ("cls", "cls+keypoints", "tokens"):
            problems.append(f"vision_pool must be 'cls', 'cls+keypoints' or 'tokens', got {self.vision_pool!r}")
        if self.keypoint_source not in ("tokens", "stem"):
            problems.append(f"keypoint_source must be 'tokens' or 'stem', got {self.keypoint_source!r}")
        elif (self.keypoint_source == "stem" and self.vision_pool == "cls+keypoints"
              and (self.vision_stem != "conv" or self.patch_size < 16)):
            # (only read with keypoints pooled: a "cls" override of the small preset leaves it unused)
            problems.append("keypoint_source 'stem' needs vision_stem 'conv' with patch_size >= 16")
        if self.state_inputs not in ("all", "gripper"):
            problems.append(f"state_inputs must be 'all' or 'gripper', got {self.state_inputs!r}")
        if not 0.0 <= self.state_dropout < 1.0:
            problems.append(f"state_dropout must be in [0, 1), got {self.state_dropout}")
        if self.state_dropout and not (self.state_fk or self.state_inputs == "gripper"):
            problems.append("state_dropout needs a standardised state (state_fk or state_inputs 'gripper')")
        if self.future_steps < 0 or self.future_weight < 0 or self.waypoint_weight < 0:
            problems.append("future_steps, future_weight and waypoint_weight must be >= 0")
        if self.film_layers < 1 or self.head_layers < 1:
            problems.append("film_layers and head_layers must be >= 1")
        if problems:
            raise ValueError("invalid PolicyConfig: " + "; ".join(problems))

    @property
    def n_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def step_feature_dim(self) -> int:
        """Width of one time step's fused features before the decoder's input projection."""
        return self.n_views * self.embed_dim + self.state_width

    def to_dict(self) -> dict:
        # fields added after the first base files are left out at their defaults, so those
        # files (and their fingerprints, which hash this dict) stay valid
        d = dataclasses.asdict(self)
        for name in LATER_FIELDS:
            if d[name] == _DEFAULTS[name]:
                del d[name]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {', '.join(unknown)}")
        return cls(**d)


LATER_FIELDS = ("vision_stem", "vision_pool", "keypoints", "keypoint_source", "task_standardise", "state_inputs", "state_fk", "fk_rotation", "state_noise", "aux_l1", "state_dropout",
               "future_steps", "future_weight", "waypoint_weight")
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(PolicyConfig)}


def paper() -> PolicyConfig:
    # CLIP ViT-B/16 at 128 px (8x8 patches) + CLIP text tower: 149.5M.
    # GPT-2: 6 layers, 8 heads; width 544 (8 x 68) is the width at which 6 GPT-2 blocks
    # plus the input projection give the paper's 21.78M (the paper does not state it).
    return PolicyConfig()


def small() -> PolicyConfig:
    # TAIL's structure at a width two CPU cores train (results/learning/ABLATIONS.md says
    # what each departure from `paper` gave): a convolutional stem in front of the vision
    # transformer (a 4 x 4 token grid at 128 px: an 8 x 8 grid cost 3.5x more per image
    # for a step dominated by image encodings), the class token plus spatial-softmax
    # keypoints per view on the conv stem's stride-8 map, task embeddings standardised over the
    # pretraining instructions, the flange pose from forward kinematics beside the 9-D state,
    # and an L1 term on the acted mode's mean beside the GMM NLL.
    return PolicyConfig(
        patch_size=32, vision_stem="conv", vision_pool="cls+keypoints", keypoints=32,
        keypoint_source="stem", task_standardise=True,
        state_fk=True, fk_rotation=False, state_noise=0.2, min_std=0.1, aux_l1=5.0,
        vision_width=128, vision_layers=4, vision_heads=4,
        vocab_size=514,  # the offline byte-level tokenizer's vocabulary (no BPE merges)
        text_width=128, text_layers=4, text_heads=4, embed_dim=128,
        state_width=32, film_hidden=64,
        n_embd=128, n_layer=4, n_head=8, head_hidden=256,
    )


PRESETS = {"paper": paper, "small": small}


def preset(name: str, **overrides) -> PolicyConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]()
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


def parse_overrides(items: list[str]) -> dict:
    """['n_layer=2', 'dropout=0.0'] -> {'n_layer': 2, 'dropout': 0.0} (values as JSON, else str)."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set takes KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except ValueError:
            out[k.strip()] = v
    return out
