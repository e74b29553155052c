"""Hyper-parameters of MIMO-Q and of the comparison algorithms, in one dataclass, and the
per-algorithm, per-dataset presets.

Defaults follow the paper (§5) where it speaks and EDAC / CORL, which the paper follows,
where it is silent (see BUILD_NOTES.md). The fields of the other
algorithms default to their authors' published settings; ``PRESETS`` holds the
per-dataset ones, each with its source.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

CriticKind = Literal["mimo", "ensemble"]
Batching = Literal["tile", "split"]
BCTerm = Literal["likelihood", "squashed_mean"]
# Every algorithm the harness can train; ``mimoq_jax.algorithms`` maps each to its agent.
Algo = Literal["mimoq", "sac_n", "edac", "cql", "pbrl", "bc", "td3_bc", "iql", "rebrac"]
ALGORITHMS: tuple[str, ...] = get_args(Algo)
# Algorithms whose schedule spans the run: the training program sets their
# ``lr_decay_steps`` to its --steps unless the flag is given.
LR_DECAY_ALGOS: tuple[str, ...] = ("iql",)


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything that defines one agent: MIMO-Q (``algo="mimoq"``) or a comparison system.

    Shape-changing fields (``algo``, ``num_members``, ``hidden_dims``, ``batching``, the
    numbers of sampled actions) are static; ``beta``, the learning rates,
    ``target_entropy_scale`` and each algorithm's scalars (the names
    ``mimoq_jax.algorithms.sweepable(algo)`` lists, the keywords of its agent's ``init``)
    can also be swept by vmapping (they become leaves of the train state).

    The critic follows from ``algo`` (``critic_of``): MIMO-Q uses the rank-one MIMO critic,
    every other algorithm a naive ensemble.
    """

    algo: Algo = "mimoq"
    num_members: int = 10  # K (N of SAC-N / EDAC, number of Q-functions of CQL / PBRL)
    batching: Batching = "tile"
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    actor_hidden_dims: tuple[int, ...] = (256, 256, 256)
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 5e-3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    beta: float = 0.0  # weight of log pi(a|s) of dataset actions in the actor loss
    # Not in the paper: weigh the likelihood term by beta * mean|min_k Q(s, a')| of the batch
    # (no gradient), as TD3+BC scales its BC term, so one beta can hold across reward scales.
    beta_q_scaled: bool = False
    policy_freq: int = 2  # actor + alpha step once every `policy_freq` critic steps
    entropy_bonus: bool = True  # keep -alpha log pi(a'|s') in the critic target
    init_alpha: float = 1.0
    target_entropy_scale: float = 1.0  # target entropy = -scale * |A|
    argmin_backward: bool = True  # actor gradient through the arg-min head only (MIMO)
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    action_clip_eps: float = 1e-6  # dataset actions clipped into (-1+eps, 1-eps) before atanh
    # What beta weighs in the actor loss. "likelihood" (the paper's): log pi(a|s) of the
    # dataset action under the tanh-Gaussian policy, whose std the data's spread then
    # sets. "squashed_mean" (not in the paper): log N(a; tanh(mean(s)), I) =
    # -||a - tanh(mean(s))||^2 / 2 + const, a likelihood with the std left out, so the
    # std is the temperature's and the critic's to set and an action at the bound counts
    # at most 2 per coordinate (BUILD_NOTES, "MIMO-Q on the mixed sets").
    bc_term: BCTerm = "likelihood"
    # Not in the paper: a LayerNorm after every hidden ReLU of the critic (shared scale and
    # offset across MIMO members; per member in an ensemble), as ReBRAC's and RLPD's
    # critics. It bounds how far Q can extrapolate, which stops the min-over-heads backup
    # from compounding (BUILD_NOTES, "MIMO-Q on the mixed sets").
    critic_layer_norm: bool = False
    # Not in the paper: > 0 clips the temperature at this value after each step (0: SAC's
    # unbounded auto-tuning).
    alpha_max: float = 0.0
    # A probe, not a fix and not in the paper: the std of the critic target's a' draw as a
    # fraction of the policy's (1: a' ~ pi(.|s'), the paper's; 0: a' = tanh(mean), the
    # policy's mode). log pi(a'|s') stays the policy's own density at that a'. It separates
    # "the target values near-random actions of a wide policy" from the min-over-heads
    # pessimism (BUILD_NOTES, "MIMO-Q on the mixed sets").
    target_action_std: float = 1.0

    # --- EDAC (An et al. 2021): SAC-N + eta * ensemble-gradient similarity
    eta: float = 1.0  # weight of the mean pairwise cosine similarity of the action-gradients
    # --- CQL (Kumar et al. 2020), SAC-based CQL(H) with importance-sampled logsumexp
    cql_alpha: float = 10.0  # weight of the conservative term (CORL's D4RL MuJoCo value)
    cql_num_actions: int = 10  # actions sampled per state from each of U(-1,1), pi(s), pi(s')
    cql_lagrange: bool = False  # tune the weight by dual ascent towards cql_target_gap
    cql_target_gap: float = 5.0  # Lagrange only: wanted (logsumexp - data Q) gap
    cql_temperature: float = 1.0  # T of T * logsumexp(Q / T)
    # --- PBRL (Bai et al. 2022): targets penalised by the ensemble's std, OOD pseudo-targets
    pbrl_beta_in: float = 0.01  # std penalty in the in-distribution target
    pbrl_ood_start: float = 5.0  # OOD penalty weight at step 0 ...
    pbrl_ood_mid: float = 1.0  # ... falling linearly to this at pbrl_ood_warmup_steps ...
    pbrl_ood_warmup_steps: int = 50_000
    pbrl_ood_decay: float = 1.01  # ... then divided by this every 1000 steps ...
    pbrl_ood_min: float = 0.2  # ... down to this floor
    pbrl_ood_next_weight: float = 0.1  # penalty weight of the OOD actions at s' (fixed)
    pbrl_num_ood_actions: int = 10  # policy actions sampled per state at s and at s'
    pbrl_prior_scale: float = 0.0  # > 0: PBRL-prior (a fixed random prior ensemble added)
    # --- data transforms the agent owns (mimoq_jax.data.transforms), any algorithm
    normalize_states: bool = False  # s -> (s - mean) / (std + 1e-3) of the dataset's states
    normalize_rewards: bool = False  # r -> r * 1000 / (max - min episode return)
    # --- TD3-BC (Fujimoto & Gu 2021): deterministic actor, -lambda Q(s, pi(s)) + MSE to a
    td3bc_alpha: float = 2.5  # lambda = alpha / mean|Q(s, pi(s))| (no gradient)
    policy_noise: float = 0.2  # std of the target policy smoothing noise ...
    noise_clip: float = 0.5  # ... clipped to +-noise_clip
    # --- IQL (Kostrikov et al. 2021): expectile V, Q to r + gamma V(s'), AWR actor
    iql_expectile: float = 0.7  # tau of the expectile loss of V against min_k Qbar_k
    iql_temperature: float = 3.0  # beta of exp(beta (Q - V)), locomotion
    iql_max_weight: float = 100.0  # advantage weights clipped at this
    lr_decay_steps: int = 1_000_000  # cosine decay of IQL's actor lr over this many steps
    # --- ReBRAC (Tarasov et al. 2023): TD3-BC with a BC penalty in the actor and in the
    # critic's target, LayerNorm in the critic (policy_noise / noise_clip as TD3-BC's);
    # the defaults are CORL's Config defaults, the presets set them per dataset
    rebrac_actor_bc: float = 1.0  # beta_1: weight of ||pi(s) - a||^2 in the actor loss
    rebrac_critic_bc: float = 1.0  # beta_2: weight of ||a' - a_next||^2 in the target

    def validate(self) -> None:
        """Refuse settings that cannot run, with a message naming the field."""
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {', '.join(ALGORITHMS)}; got {self.algo!r}")
        if self.bc_term not in get_args(BCTerm):
            raise ValueError(f"bc_term must be one of {', '.join(get_args(BCTerm))}, got "
                             f"{self.bc_term!r}")
        if self.batching not in ("tile", "split"):
            raise ValueError(f"batching must be 'tile' or 'split', got {self.batching!r}")
        if self.num_members < 1:
            raise ValueError(f"K (num_members) must be >= 1, got {self.num_members}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1], got {self.tau}")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if self.policy_freq < 1:
            raise ValueError(f"policy_freq must be >= 1, got {self.policy_freq}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.batching == "split" and self.batch_size % self.num_members:
            raise ValueError(
                f"batching='split' needs batch_size divisible by K: "
                f"{self.batch_size} % {self.num_members} != 0")
        if self.batching == "split" and critic_of(self.algo) == "ensemble":
            raise ValueError(f"batching='split' is defined for the MIMO critic (algo='mimoq') "
                             f"only, not algo={self.algo!r}")
        if self.algo in ("edac", "pbrl") and self.num_members < 2:
            raise ValueError(f"algo={self.algo!r} needs K (num_members) >= 2: its penalty is "
                             f"computed across members, got {self.num_members}")
        for name in ("eta", "cql_alpha", "pbrl_beta_in", "pbrl_ood_start", "pbrl_ood_mid",
                     "pbrl_ood_min", "pbrl_ood_next_weight", "pbrl_prior_scale"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("cql_num_actions", "pbrl_num_ood_actions", "pbrl_ood_warmup_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.cql_temperature <= 0:
            raise ValueError(f"cql_temperature must be > 0, got {self.cql_temperature}")
        for name in ("td3bc_alpha", "policy_noise", "noise_clip", "iql_temperature",
                     "rebrac_actor_bc", "rebrac_critic_bc"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.iql_expectile < 1.0:
            raise ValueError(f"iql_expectile must lie in (0, 1), got {self.iql_expectile}")
        if self.iql_max_weight <= 0:
            raise ValueError(f"iql_max_weight must be > 0, got {self.iql_max_weight}")
        if self.lr_decay_steps < 1:
            raise ValueError(f"lr_decay_steps must be >= 1, got {self.lr_decay_steps}")
        if self.pbrl_ood_decay < 1:
            raise ValueError(f"pbrl_ood_decay must be >= 1 (a decay), got {self.pbrl_ood_decay}")
        for lr_name in ("actor_lr", "critic_lr", "alpha_lr"):
            if getattr(self, lr_name) <= 0:
                raise ValueError(f"{lr_name} must be > 0, got {getattr(self, lr_name)}")
        if self.init_alpha <= 0:
            raise ValueError(f"init_alpha must be > 0, got {self.init_alpha}")
        if self.alpha_max < 0:
            raise ValueError(f"alpha_max must be >= 0 (0: unbounded), got {self.alpha_max}")
        if not 0.0 <= self.target_action_std <= 1.0:
            raise ValueError(f"target_action_std must lie in [0, 1] (a fraction of the "
                             f"policy's std), got {self.target_action_std}")
        if self.alpha_max and self.init_alpha > self.alpha_max:
            raise ValueError(f"init_alpha {self.init_alpha} is above alpha_max "
                             f"{self.alpha_max}")
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError(f"hidden_dims must be positive sizes, got {self.hidden_dims}")


def critic_of(algo: str) -> CriticKind:
    """The critic an algorithm uses: the rank-one MIMO critic for MIMO-Q, else an ensemble."""
    return "mimo" if algo == "mimoq" else "ensemble"


DATASET_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")

# PRESETS[algo][key] = {Config field: value, ..., "reason": source}. ``key`` is a dataset
# kind ("medium") or, where a paper tuned per environment, "<env>-<kind>" ("hopper-medium"),
# which wins over the kind. Entries hold only what differs from the Config defaults for
# that algorithm; ``preset_for`` merges the algorithm's "*" entry (settings of the method
# itself, on every dataset) under the dataset's.
_AN2021 = "An et al. 2021 (EDAC), appendix table of N and eta per D4RL MuJoCo dataset"
_CORL_CQL = ("Kumar et al. 2020 CQL(H), settings of CORL's D4RL MuJoCo configs "
             "(alpha 10, 10 actions, no Lagrange, policy lr 3e-5, no entropy backup, "
             "states normalised)")
_BAI2022 = ("Bai et al. 2022 (PBRL), authors' MuJoCo settings: N 10, beta_in 0.01, beta_ood "
            "5 -> 1 over 50k steps, policy lr 1e-4")
_BAI2022_DECAY = (_BAI2022 + "; then divided by 1.01 per 1000 steps down to 0.2 (the authors "
                  "decay on medium, medium-replay and random data only)")
_CORL_KINDS = ("medium", "medium-replay", "medium-expert")  # the kinds CORL has configs for
_CORL_SACN = "CORL's sac_n configs (N = 500 / 200 / 200 on hopper medium / medium-replay / " \
             "medium-expert, 20 on walker2d, 10 on halfcheetah)"

_FUJIMOTO2021 = ("Fujimoto & Gu 2021 (TD3+BC), paper's hyper-parameter table and authors' "
                 "code: alpha 2.5, policy noise 0.2 clipped at 0.5, policy delay 2, tau 5e-3, "
                 "lr 3e-4, 2 critics, 2 x 256 nets, batch 256, normalised states")
_KOSTRIKOV2021 = ("Kostrikov et al. 2021 (IQL), paper's appendix and authors' code for "
                  "MuJoCo locomotion: expectile 0.7, temperature 3.0, weights clipped at "
                  "100, lr 3e-4 (actor's cosine-decayed over the run), tau 5e-3, 2 Q-nets "
                  "+ V, 2 x 256 nets, batch 256, rewards x 1000 / episode return range")
_BC = ("behaviour cloning as the TD3+BC paper's and CORL's BC baseline (Fujimoto & Gu "
       "2021; Tarasov et al. 2022): deterministic actor, MSE to the data's actions, 2 x 256, "
       "lr 3e-4, batch 256, normalised states")
# What TD3-BC and IQL share as published: 2 critics, 2 x 256 nets, Adam 3e-4, tau 5e-3.
_TWO_CRITICS_256 = {"num_members": 2, "hidden_dims": (256, 256),
                    "actor_hidden_dims": (256, 256), "actor_lr": 3e-4, "critic_lr": 3e-4,
                    "tau": 5e-3, "gamma": 0.99, "batch_size": 256}

_TARASOV2023 = ("Tarasov et al. 2023 (ReBRAC), CORL's configs/offline/rebrac (corl-team/CORL "
                "@eeeeef2; the same in the authors' tinkoff-ai/ReBRAC): 2 critics with "
                "LayerNorm, 3 x 256 nets, batch 1024, lr 1e-3, tau 5e-3, policy noise 0.2 "
                "clipped at 0.5, policy delay 2, Q-normalised actor loss, states and rewards "
                "as they are")
# (beta_1 = actor_bc_coef, beta_2 = critic_bc_coef) of CORL's ReBRAC config per D4RL set.
_REBRAC_BETAS: dict[str, tuple[float, float]] = {
    "halfcheetah-random": (0.001, 0.1), "halfcheetah-medium": (0.001, 0.01),
    "halfcheetah-medium-replay": (0.01, 0.001), "halfcheetah-medium-expert": (0.01, 0.1),
    "halfcheetah-expert": (0.01, 0.01),
    "hopper-random": (0.001, 0.01), "hopper-medium": (0.01, 0.01),
    "hopper-medium-replay": (0.05, 0.5), "hopper-medium-expert": (0.1, 0.01),
    "hopper-expert": (0.1, 0.1),
    "walker2d-random": (0.01, 0.0), "walker2d-medium": (0.05, 0.1),
    "walker2d-medium-replay": (0.05, 0.01), "walker2d-medium-expert": (0.01, 0.01),
    "walker2d-expert": (0.01, 0.5),
}


def _median_betas(kind: str) -> dict:
    """A dataset kind in no named env: each beta the median of its three envs' values."""
    b1, b2 = zip(*(_REBRAC_BETAS[f"{env}-{kind}"] for env in ("halfcheetah", "hopper",
                                                              "walker2d")))
    return {"rebrac_actor_bc": sorted(b1)[1], "rebrac_critic_bc": sorted(b2)[1],
            "reason": _TARASOV2023 + f"; betas: per coefficient the median of CORL's "
                      f"halfcheetah, hopper and walker2d {kind} values (no env named)"}


PRESETS: dict[str, dict[str, dict]] = {
    # MIMO-Q in the paper's form (section 4): the entropy bonus in the target and a fixed
    # beta. The paper searched K in [2, 20] and beta in [0, 1] ([0, 1000] on expert data)
    # but published neither; K = 10 is its K ablation's best.
    "mimoq": {
        "*": {"num_members": 10, "entropy_bonus": True, "beta_q_scaled": False,
              "reason": "the paper's method: entropy bonus in the target, fixed beta"},
        "random": {"beta": 0.0, "reason": "paper's range [0, 1]; 0: nothing worth imitating "
                                          "in uniformly random data"},
        **{kind: {"beta": 1.0, "reason": "paper's range [0, 1] on non-expert data; its top, "
                                         "since a weaker fixed weight lost the actor's "
                                         "gradient to growing Q in our probes (BUILD_NOTES)"}
           for kind in ("medium", "medium-replay", "medium-expert")},
        "expert": {"beta": 100.0, "reason": "paper's range [0, 1000] on expert data; 100 "
                                            "scored best of 1 / 10 / 100 in the walker2d-trpo "
                                            "probe (BUILD_NOTES)"},
    },
    # SAC-N: this agent with a dense ensemble, beta = 0, the actor every step (An et al.).
    "sac_n": {
        "*": {"beta": 0.0, "policy_freq": 1,
              "reason": "An et al. 2021: SAC with N critics, actor every step"},
        **{kind: {"num_members": 10, "reason": "no CORL sac_n config for this dataset: N = "
                  "10 (halfcheetah's, the smallest CORL publishes)"} for kind in DATASET_KINDS},
        **{f"walker2d-{kind}": {"num_members": 20, "reason": _CORL_SACN} for kind in _CORL_KINDS},
        **{f"halfcheetah-{kind}": {"num_members": 10, "reason": _CORL_SACN}
           for kind in _CORL_KINDS},
        "hopper-medium": {"num_members": 500, "reason": _CORL_SACN},
        "hopper-medium-replay": {"num_members": 200, "reason": _CORL_SACN},
        "hopper-medium-expert": {"num_members": 200, "reason": _CORL_SACN},
    },
    "edac": {
        "*": {"beta": 0.0, "policy_freq": 1, "reason": "An et al. 2021: SAC-N + eta term"},
        **{kind: {"num_members": 10, "eta": 1.0, "reason": _AN2021 + " (default for envs "
                  "it did not list)"} for kind in DATASET_KINDS},
        "halfcheetah-random": {"num_members": 10, "eta": 0.0, "reason": _AN2021},
        "halfcheetah-medium": {"num_members": 10, "eta": 1.0, "reason": _AN2021},
        "halfcheetah-medium-replay": {"num_members": 10, "eta": 1.0, "reason": _AN2021},
        "halfcheetah-medium-expert": {"num_members": 10, "eta": 5.0, "reason": _AN2021},
        "halfcheetah-expert": {"num_members": 10, "eta": 1.0, "reason": _AN2021},
        "hopper-random": {"num_members": 50, "eta": 0.0, "reason": _AN2021},
        "hopper-medium": {"num_members": 50, "eta": 1.0, "reason": _AN2021},
        "hopper-medium-replay": {"num_members": 50, "eta": 1.0, "reason": _AN2021},
        "hopper-medium-expert": {"num_members": 50, "eta": 1.0, "reason": _AN2021},
        "hopper-expert": {"num_members": 50, "eta": 1.0, "reason": _AN2021},
        "walker2d-random": {"num_members": 10, "eta": 1.0, "reason": _AN2021},
        "walker2d-medium": {"num_members": 10, "eta": 1.0, "reason": _AN2021},
        "walker2d-medium-replay": {"num_members": 10, "eta": 1.0, "reason": _AN2021},
        "walker2d-medium-expert": {"num_members": 10, "eta": 5.0, "reason": _AN2021},
        "walker2d-expert": {"num_members": 10, "eta": 5.0, "reason": _AN2021},
    },
    "cql": {
        "*": {"num_members": 2, "beta": 0.0, "policy_freq": 1, "entropy_bonus": False,
              "actor_lr": 3e-5, "alpha_lr": 3e-5, "critic_lr": 3e-4, "cql_alpha": 10.0,
              "cql_num_actions": 10, "cql_lagrange": False, "cql_temperature": 1.0,
              "normalize_states": True, "reason": _CORL_CQL},
        **{kind: {"reason": _CORL_CQL} for kind in DATASET_KINDS},
        # of CORL's 18 MuJoCo CQL configs only hopper/medium_v2 scales the rewards
        "hopper-medium": {"normalize_rewards": True,
                          "reason": _CORL_CQL + "; its hopper-medium config alone also "
                                    "scales rewards by 1000 / the dataset's return range"},
    },
    "pbrl": {
        "*": {"num_members": 10, "beta": 0.0, "policy_freq": 1, "entropy_bonus": False,
              "actor_lr": 1e-4, "alpha_lr": 1e-4, "critic_lr": 3e-4, "pbrl_beta_in": 0.01,
              "pbrl_num_ood_actions": 10, "pbrl_ood_next_weight": 0.1, "reason": _BAI2022},
        **{kind: {"pbrl_ood_start": 5.0, "pbrl_ood_mid": 1.0, "pbrl_ood_min": 0.2,
                  "reason": _BAI2022_DECAY} for kind in ("random", "medium", "medium-replay")},
        "medium-expert": {"pbrl_ood_start": 5.0, "pbrl_ood_mid": 1.0, "pbrl_ood_min": 1.0,
                          "reason": _BAI2022 + "; then constant 1.0 (the authors do not "
                                    "decay it on medium-expert data)"},
        "expert": {"pbrl_ood_start": 2.0, "pbrl_ood_mid": 2.0, "pbrl_ood_min": 2.0,
                   "reason": "Bai et al. 2022, authors' code: a constant OOD weight 2.0 on "
                             "expert data (OOD actions are useless there)"},
    },
    # num_members 1: BC has no critic (the run folder and status line say K1).
    "bc": {
        "*": {"num_members": 1, "policy_freq": 1, "actor_hidden_dims": (256, 256),
              "actor_lr": 3e-4, "batch_size": 256, "normalize_states": True,
              "normalize_rewards": False, "reason": _BC},
        **{kind: {"reason": _BC} for kind in DATASET_KINDS},
    },
    "td3_bc": {
        "*": {**_TWO_CRITICS_256, "policy_freq": 2, "td3bc_alpha": 2.5, "policy_noise": 0.2,
              "noise_clip": 0.5, "normalize_states": True, "normalize_rewards": False,
              "reason": _FUJIMOTO2021},
        **{kind: {"reason": _FUJIMOTO2021} for kind in DATASET_KINDS},
    },
    "iql": {
        "*": {**_TWO_CRITICS_256, "policy_freq": 1, "iql_expectile": 0.7,
              "iql_temperature": 3.0, "iql_max_weight": 100.0, "normalize_states": False,
              "normalize_rewards": True, "reason": _KOSTRIKOV2021},
        **{kind: {"reason": _KOSTRIKOV2021} for kind in DATASET_KINDS},
    },
    "rebrac": {
        "*": {"num_members": 2, "hidden_dims": (256, 256, 256),
              "actor_hidden_dims": (256, 256, 256), "actor_lr": 1e-3, "critic_lr": 1e-3,
              "tau": 5e-3, "gamma": 0.99, "batch_size": 1024, "policy_freq": 2,
              "policy_noise": 0.2, "noise_clip": 0.5, "normalize_states": False,
              "normalize_rewards": False, "reason": _TARASOV2023},
        **{kind: _median_betas(kind) for kind in DATASET_KINDS},
        **{key: {"rebrac_actor_bc": b1, "rebrac_critic_bc": b2,
                 "reason": _TARASOV2023 + f"; betas ({b1:g}, {b2:g}): its {key} config"}
           for key, (b1, b2) in _REBRAC_BETAS.items()},
    },
}


# Named settings of an algorithm besides its published ones (``"paper"``, which PRESETS
# holds): this project's MIMO-Q variant weighs the likelihood term by beta x mean|Q| (no
# gradient; as TD3+BC scales its BC term, so one beta holds across reward scales) and
# drops the entropy bonus from the target. Not the paper's method; why it exists and what
# it costs or wins is in BUILD_NOTES.md and the results campaign.
VARIANTS: dict[str, dict[str, dict[str, dict]]] = {
    "mimoq": {"qscaled": {
        "random": {"num_members": 10, "beta": 0.0,
                   "reason": "ours: no behaviour worth imitating in uniformly random data"},
        **{kind: {"num_members": 10, "beta": 1.0, "beta_q_scaled": True,
                  "entropy_bonus": False,
                  "reason": "search on walker2d-trpo (data 49.5), 10k steps: fixed beta "
                            "1 / 10 / 100 scored 5.4 / 10.5 / 19.6 (1 and 10 collapsing); "
                            "beta x mean|Q| 21.4 with the entropy bonus but Q -> -3100, "
                            "22.3 at 7.5k without it, Q positive"}
           for kind in ("medium", "medium-replay", "medium-expert", "expert")},
    }},
}
# The paper's form (fixed beta, entropy bonus in the target) with three settings, none of
# them in the paper: LayerNorm in the critic, alpha <= 1, and dataset actions clipped at
# 1 - 1e-2 before the inverse tanh of the likelihood term. Chosen by the 20k-step probes on
# the mixed sets (BUILD_NOTES, "MIMO-Q on the mixed sets"); the default until walker2d-mixed
# showed its likelihood term pinning the policy (ln_sqmean below is the default now).
_LN = {"critic_layer_norm": True, "alpha_max": 1.0, "action_clip_eps": 1e-2}
VARIANTS["mimoq"]["paper_ln"] = {
    key: {**entry, **_LN, "reason": entry["reason"] + "; plus (not in the paper) a "
          "LayerNorm after every hidden ReLU of the critic, alpha <= 1 and the likelihood's "
          "dataset actions clipped at 1 - 1e-2: in the 20k-step probes LayerNorm held Q on "
          "hopper-mixed where qscaled's ran away, and the clip halved walker2d-mixed's "
          "policy std (BUILD_NOTES)"} if key == "*" else dict(entry)
    for key, entry in PRESETS["mimoq"].items()}
# The recommended MIMO-Q (the default): paper_ln with the data term's std left out, beta
# weighing -||a - tanh(mean(s))||^2 / 2 instead of log pi(a|s), at 0.8 x mean|Q| (TD3-BC's
# alpha = 2.5 for its squared error, with the Gaussian's 1/2). Not in the paper. On
# walker2d-mixed the likelihood of a mixture with uniform actions held the policy's std at
# ~0.9 and the policy at 9-13 for 60k steps, at K = 10 and at K = 2 alike; this form's
# probe averaged 91.2 over 20k-40k there, and 68.9 on hopper-mixed (paper_ln 74.8), whose Q
# fell 82 -> 70 at a pessimism ratio of 1.4-1.6 (BUILD_NOTES, "What fails on
# walker2d-mixed").
_SQMEAN_BETA = 0.8
VARIANTS["mimoq"]["ln_sqmean"] = {
    "*": {**VARIANTS["mimoq"]["paper_ln"]["*"], "bc_term": "squashed_mean",
          "beta_q_scaled": True,
          "reason": VARIANTS["mimoq"]["paper_ln"]["*"]["reason"] + "; and beta weighs "
          "-||a - tanh(mean)||^2 / 2 (the std left out) at beta x mean|Q|: on walker2d-mixed "
          "the likelihood pinned the policy's std (BUILD_NOTES)"},
    "random": dict(PRESETS["mimoq"]["random"]),
    **{kind: {"beta": _SQMEAN_BETA, "reason": "0.8 x mean|Q|: TD3-BC's 2.5 / mean|Q| "
              "against its squared error, with the Gaussian's 1/2; probed on the mixed "
              "sets (medium-replay), the other kinds not"}
       for kind in ("medium", "medium-replay", "medium-expert", "expert")},
}
# K = 5 on medium-replay data, as the paper searched K per dataset in [2, 20]. On
# walker2d-mixed K = 10's min over heads drove Q on the episode-start states below zero
# (the mean reward 2.65), the actor's data term then won there and the policy fell at some
# evaluations (0.2 on two of three seeds); at K = 5 (Royston 1.19 against 1.56) start-state
# Q stayed positive and three seeds scored 99.5 +- 1.7 against 78.6 +- 14.5, and on
# hopper-mixed K = 5 held (77.5 +- 0.5 against 78.8 +- 0.7) (BUILD_NOTES, "K = 5 on the
# mixed sets"; README, "Results campaign"). Other kinds keep K = 10: on halfcheetah-trpo
# (medium) a K = 5 seed tied K = 10's score with a steadier critic, a tie that does not move
# the default; the other kinds were not probed.
_SQMEAN_MIXED_K = 5
_replay = VARIANTS["mimoq"]["ln_sqmean"]["medium-replay"]
_replay.update(num_members=_SQMEAN_MIXED_K, reason=_replay["reason"] + "; K = 5: at K = 10 "
               "the min over heads drove Q on walker2d-mixed's episode-start states below "
               "zero and the policy fell (BUILD_NOTES, \"K = 5 on the mixed sets\")")
PAPER_PRESET = "paper"
# The preset a run gets without ``preset=``; every algorithm not named here: "paper".
DEFAULT_PRESET: dict[str, str] = {"mimoq": "ln_sqmean"}


def preset_names(algo: str) -> tuple[str, ...]:
    """The presets ``algo`` has: ``"paper"`` (its published settings) and its variants."""
    return (PAPER_PRESET, *VARIANTS.get(algo, {}))


def default_preset(algo: str) -> str:
    return DEFAULT_PRESET.get(algo, PAPER_PRESET)


def _preset_table(algo: str, preset: str | None) -> dict[str, dict]:
    if algo not in PRESETS:
        raise ValueError(f"no presets for algo {algo!r}; known: {', '.join(PRESETS)}")
    name = preset or default_preset(algo)
    if name == PAPER_PRESET:
        return PRESETS[algo]
    if name not in VARIANTS.get(algo, {}):
        raise ValueError(f"algo {algo!r} has no preset {name!r}; it has: "
                         f"{', '.join(preset_names(algo))}")
    return VARIANTS[algo][name]


def preset_for(algo: str, dataset: str, env: str | None = None,
               preset: str | None = None) -> dict:
    """The preset Config fields of ``algo`` on a D4RL dataset kind (``medium``, ...) in
    ``env`` (``hopper``, ...; optional): the algorithm's own settings, then the dataset's,
    then the environment-specific ones where the source tuned per environment. ``preset``
    names the table (``"paper"`` or a variant of ``preset_names(algo)``; default
    ``default_preset(algo)``). Only Config fields (no ``reason``), so the result can go
    into ``dataclasses.replace``."""
    table = _preset_table(algo, preset)
    if dataset not in DATASET_KINDS:
        raise ValueError(f"no preset for dataset {dataset!r}; known: "
                         f"{', '.join(DATASET_KINDS)}")
    out: dict = {}
    for key in ("*", dataset, f"{env}-{dataset}" if env else None):
        out.update(table.get(key, {}))
    out.pop("reason", None)
    return out


def method_preset(algo: str, preset: str | None = None) -> dict:
    """The settings of ``algo``'s method itself (its ``"*"`` entry), for data of a kind
    with no per-dataset preset (e.g. Minari's ``simple``)."""
    out = dict(_preset_table(algo, preset).get("*", {}))
    out.pop("reason", None)
    return out


def preset_reason(algo: str, dataset: str, env: str | None = None,
                  preset: str | None = None) -> str:
    """Where the preset ``preset_for(algo, dataset, env, preset)`` comes from, in one line."""
    table = _preset_table(algo, preset)
    entry = table.get(f"{env}-{dataset}") if env else None
    return (entry or table.get(dataset) or table.get("*", {})).get("reason", "")


# Table 5 of the paper: its four cells, by (entropy bonus in the target, beta > 0).
TABLE5_CELLS = {(True, True): "entropy + likelihood (the full method)",
                (True, False): "entropy only", (False, True): "likelihood only",
                (False, False): "neither"}


def method_summary(config: Config) -> str:
    """What ``config`` runs, in one line: for MIMO-Q the likelihood weight, its scaling and
    the entropy bonus, and whether that is the paper's method (start-up line, records)."""
    c = config
    head = f"{c.algo} K={c.num_members} hidden={list(c.hidden_dims)}"
    if c.algo != "mimoq":
        return head
    beta = f"beta {c.beta:g} x mean|Q| (not in the paper)" if c.beta_q_scaled \
        else f"beta {c.beta:g} fixed"
    bonus = "entropy bonus in the target" if c.entropy_bonus else "no entropy bonus"
    default_clip = next(f.default for f in dataclasses.fields(Config)
                        if f.name == "action_clip_eps")
    extras = ([] if not c.critic_layer_norm else ["LayerNorm critic"]) + (
        [] if not c.alpha_max else [f"alpha <= {c.alpha_max:g}"]) + (
        [] if c.action_clip_eps == default_clip
        else [f"likelihood actions clipped at 1 - {c.action_clip_eps:g}"]) + (
        [] if c.bc_term == "likelihood"
        else ["beta weighs -||a - tanh(mean)||^2 / 2, the std left out"])
    added = f", {', '.join(extras)} (not in the paper)" if extras else ""
    if c.beta_q_scaled:
        form = "the project's variant, not the paper's method"
    else:
        cell = TABLE5_CELLS[(c.entropy_bonus, c.beta > 0)]
        form = (f"the paper's form with those additions, Table-5 cell: {cell}"
                if extras else f"the paper's form, Table-5 cell: {cell}")
    return f"{head} batching={c.batching}: {beta}, {bonus}{added} -- {form}"
