"""The method table: one :class:`Method` record per method, which everything else reads.

A method is the stages it trains (in order), the token its policy is trained on, the token it
is conditioned on at evaluation (:mod:`d2t2.conditioning` computes each kind), the modules its
bundle keeps and the actor that runs it. The pipeline (which stages, which label columns), the
bundle export (which modules), the evaluation engine and serving (which actor, which token), the
registry tags, the config registry (``TASK-METHOD`` experiments) and ``benchmarks/methods.py``
all look methods up here; adding a method is one record plus its stage code.

Torch-free, so config validation and ``--help`` can read it without importing models.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from d2t2.errors import ConfigError

#: Trained stages, in the order any method may run them.
STAGE_NAMES = ("value", "guidance", "latent", "policy")


@dataclass(frozen=True)
class TokenKind:
    """One kind of conditioning token: everything the policy stage, :mod:`d2t2.conditioning`,
    the actors and this table need to know about it, in one record.

    ``column`` is the label column the evaluation-time token reproduces on replayed dataset
    episodes (DT's with each episode's own return as the target) and the policy's default
    training column; ``modules`` the stages that compute it at evaluation (and that a bundle
    must therefore keep); ``width`` its size in front of each step (``scalar`` 1,
    ``observation`` obs_dim, ``latent`` the VAE's latent_dim, ``none`` 0); ``normalisation``
    how the policy turns the raw token into its input (``return_scale``: divided by the
    dataset's return scale; ``observation``: the observation statistics; ``none``: as is).
    """

    name: str
    column: str | None
    modules: tuple[str, ...]
    width: Literal["none", "scalar", "observation", "latent"]
    normalisation: Literal["none", "return_scale", "observation"]

    @property
    def reads_guidance(self) -> bool:
        """Computed from g_zeta's output (and so from its window or KV cache)."""
        return "guidance" in self.modules

    def size(self, obs_dim: int, latent_dim: int | None = None) -> int:
        """The token's width for a policy on ``obs_dim`` observations."""
        if self.width == "latent":
            if latent_dim is None:
                raise ValueError(f"a {self.name!r} token needs latent_dim (the VAE's)")
            return int(latent_dim)
        return {"none": 0, "scalar": 1, "observation": int(obs_dim)}[self.width]


#: Every kind of conditioning token (d2t2.conditioning computes each): V(s_t) is the ``value``
#: column, g_zeta's output the ``guidance`` column, its VAE encoding the ``latent`` column.
TOKENS: dict[str, TokenKind] = {
    t.name: t
    for t in (
        TokenKind("none", None, (), "none", "none"),
        TokenKind("rtg", "returns_to_go", (), "scalar", "return_scale"),
        TokenKind("value", "value", ("value",), "scalar", "return_scale"),
        TokenKind("guidance", "guidance", ("guidance",), "observation", "observation"),
        TokenKind("latent", "latent", ("guidance", "latent"), "latent", "none"),
    )
}
TOKEN_KINDS = tuple(TOKENS)


def get_token(kind: str) -> TokenKind:
    try:
        return TOKENS[kind]
    except KeyError:
        raise ValueError(f"token kind must be one of {TOKEN_KINDS}, got {kind!r}") from None


Origin = Literal["baseline", "paper", "ours"]


@dataclass(frozen=True)
class Method:
    """One method of the table.

    ``token`` is the kind of the policy's conditioning token (how it is embedded and, at
    evaluation, how :mod:`d2t2.conditioning` computes it); ``training_column`` the label column
    the policy is trained on; :attr:`evaluation_column` the label column that the evaluation
    token reproduces when dataset episodes are replayed through the evaluation path
    (:attr:`TokenKind.column`). Where the two columns differ the method trains on a hindsight
    quantity and is steered by an estimate of it at evaluation (DT at a target return, VDT, the
    hindsight variants); where they agree, a mismatch is a bug (tests/test_conditioning.py).
    """

    name: str
    summary: str
    stages: tuple[str, ...]
    origin: Origin
    token: str | None = None  # None: no policy (IQL acts with its own actor)
    training_column: str | None = None
    #: ``steering``: ours, the code among g_zeta's likely ones whose action the critic values most
    #: (d2t2.actors.SteeringActor)
    actor: Literal["transformer", "iql", "steering"] = "transformer"
    #: an ablation: run as ``method=NAME`` on a task's experiment, no ``TASK-NAME`` config
    diagnostic: bool = False
    #: the stage params the method cannot run without, ``{stage: {param: value}}``: what its
    #: derived ``TASK-NAME`` experiment sets over the task's base config, and what
    #: d2t2.config.load checks every experiment of the method holds
    stage_params: Mapping[str, Mapping[str, Any]] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        unknown = set(self.stages) - set(STAGE_NAMES)
        if unknown or list(self.stages) != sorted(self.stages, key=STAGE_NAMES.index):
            raise ValueError(f"{self.name}: stages {self.stages} are not in {STAGE_NAMES} order")
        if self.token is not None and self.token not in TOKEN_KINDS:
            raise ValueError(f"{self.name}: token {self.token!r} is not one of {TOKEN_KINDS}")
        if (self.token is None) != ("policy" not in self.stages):
            raise ValueError(f"{self.name}: a token is needed exactly when a policy is trained")

    @property
    def bundle_modules(self) -> tuple[str, ...]:
        """The modules deployment needs: the actor's, and whatever computes its token at
        evaluation (the value stage is only a teacher for the D2T2 methods)."""
        if self.actor == "iql":
            return ("value",)
        if self.actor == "steering":  # the critic scores the candidate codes at every step
            return tuple(m for m in STAGE_NAMES if m in self.stages)
        needs = TOKENS[self.token].modules
        return tuple(m for m in STAGE_NAMES if m in needs or m == "policy")

    @property
    def reproduction(self) -> bool:
        return self.origin == "paper"

    @property
    def evaluation_column(self) -> str | None:
        """None where no dataset column is reproduced: no token, or the steering actor's token,
        which is a choice among codes rather than a function of the history."""
        if self.token is None or self.actor == "steering":
            return None
        return TOKENS[self.token].column

    @property
    def tokens_agree(self) -> bool:
        return self.training_column == self.evaluation_column


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            "bc",
            "behaviour cloning with the same transformer (no conditioning token)",
            ("policy",),
            "baseline",
            token="none",
        ),
        Method(
            "dt",
            "Decision Transformer on returns-to-go; evaluated at a target return",
            ("policy",),
            "baseline",
            token="rtg",
            training_column="returns_to_go",
        ),
        Method(
            "vdt",
            "DT whose token is IQL's Q(s_t, a_t) in training and V(s_t) at evaluation",
            ("value", "policy"),
            "baseline",
            token="value",
            training_column="q_value",
        ),
        Method("iql", "Implicit Q-Learning's actor", ("value",), "baseline", actor="iql"),
        Method(
            "d2t2-n",
            "the paper's D2T2 without the VAE: policy on g_zeta's guidance (Algorithm 2)",
            ("value", "guidance", "policy"),
            "paper",
            token="guidance",
            training_column="guidance",
        ),
        Method(
            "d2t2",
            "the paper's D2T2: policy on the VAE latent of g_zeta's guidance (Algorithm 2)",
            ("value", "guidance", "latent", "policy"),
            "paper",
            token="latent",
            training_column="latent",
        ),
        Method(
            "d2t2-steer-n",
            "ours: g_zeta a classifier over steering targets; the policy on the code of its own "
            "target; at evaluation the likely code whose action the critic values most",
            ("value", "guidance", "policy"),
            "ours",
            token="guidance",
            training_column="guidance_code",
            actor="steering",
            stage_params={"guidance": {"head": "codebook"}},
        ),
        Method(
            "d2t2-steer",
            "ours: d2t2-steer-n with the policy on the VAE encoding of the codes (eq. 7)",
            ("value", "guidance", "latent", "policy"),
            "ours",
            token="latent",
            training_column="latent_code",
            actor="steering",
            stage_params={
                "guidance": {"head": "codebook"},
                "latent": {"input_column": "guidance_code"},
            },
        ),
        Method(
            "d2t2-n-h",
            "ours (diagnostic): D2T2-n's policy trained on the hindsight targets G_t of eq. 4",
            ("value", "guidance", "policy"),
            "ours",
            token="guidance",
            training_column="guidance_target",
            diagnostic=True,
        ),
        Method(
            "d2t2-h",
            "ours (diagnostic): D2T2's policy trained on the VAE latent of the targets G_t",
            ("value", "guidance", "latent", "policy"),
            "ours",
            token="latent",
            training_column="latent_target",
            diagnostic=True,
        ),
    )
}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ConfigError(f"method {name!r} is unknown (methods: {', '.join(METHODS)})") from None


__all__ = [
    "METHODS",
    "STAGE_NAMES",
    "TOKENS",
    "TOKEN_KINDS",
    "Method",
    "TokenKind",
    "get_method",
    "get_token",
]
