"""Every learner's settings, and PipelineConfig, which holds them all: what a checkpoint stores.

Frozen dataclasses and nothing else, so that the deployed policy reads a checkpoint's
configuration without importing a learner, an optimiser or a baseline. The defaults are the
paper's; cospa_core.training.configs sets them per task and budget.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from cospa_core.tasks.interface import Task

LOSSES = ('infonce', 'sigmoid')        # CPC's: softmax InfoNCE, or the reference code's sigmoid
DECODES = ('reward', 'next_obs')       # what the baselines' VAEs reconstruct
POLICY_CODES = ('inferred', 'predicted', 'z_mean')
POLICY_LEARNERS = ('td3bc', 'iql', 'rebrac')  # the offline policy learners (learners/<name>.py)


def check_decoder(config: BORELConfig | VRNNConfig) -> None:
    """A baseline VAE's settings: a known decode target, whole calls of updates."""
    if config.decode not in DECODES:
        raise ValueError(f'decode {config.decode!r} is not one of {DECODES}')
    if config.train_steps % config.updates_per_call:
        raise ValueError('train_steps must be a multiple of updates_per_call')


class OnlineCadence:
    """How an online learner alternates collection and updates: every env takes
    steps_per_iteration steps, then one update per update_every of those transitions (a
    multiple of policy_freq). A base of TD3Config, td3_mujoco.MujocoTD3Config and
    sac.MujocoSACConfig."""

    n_envs: int
    steps_per_iteration: int
    update_every: int
    policy_freq: int

    @property
    def transitions_per_iteration(self) -> int:
        return self.n_envs * self.steps_per_iteration

    @property
    def updates_per_iteration(self) -> int:
        return self.transitions_per_iteration // self.update_every

    def __post_init__(self) -> None:
        if self.updates_per_iteration % self.policy_freq or self.updates_per_iteration == 0:
            raise ValueError(f'n_envs x steps_per_iteration / update_every '
                             f'({self.transitions_per_iteration} / {self.update_every}) must be '
                             f'a positive multiple of policy_freq {self.policy_freq}')


@dataclass(frozen=True)
class CPCConfig:
    """Paper defaults for the low-dimensional tasks (appendix B.1)."""

    latent_dim: int = 4             # d, the size of an episode code (paper: {2, 4, 6, 8} per task)
    hidden: int = 128               # width of the two hidden layers of g_enc and of f
    gru_size: int = 16              # g_ar units (paper: 16 low-dim, 32 high-dim)
    context: int = 3                # N_cpc context episodes
    offset: int = 1                 # k: the positive is episode i + k
    batch: int = 256                # rows; each row's positive is a negative of the others
    steps_per_episode: int = 16     # valid steps subsampled per episode in training, for speed
    lr: float = 3e-4
    train_steps: int = 10_000
    updates_per_call: int = 100
    loss: str = 'infonce'           # 'sigmoid': the reference code's binary cross-entropy
    n_negatives: int | None = None  # None: all batch - 1 other rows
    # > 0: beside InfoNCE, a forward model must predict each episode's (r, s' - s) from (s, a)
    # and its code, weighted so; nearby dynamics then get nearby codes (docs/results.md)
    dynamics_weight: float = 0.0

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f'loss {self.loss!r} is not one of {LOSSES}')
        if self.n_negatives is not None and not 0 < self.n_negatives < self.batch:
            raise ValueError(f'n_negatives must lie in [1, batch - 1], got {self.n_negatives}')
        if self.train_steps % self.updates_per_call:
            raise ValueError('train_steps must be a multiple of updates_per_call')
        if not self.dynamics_weight >= 0:
            raise ValueError(f'dynamics_weight must be >= 0, got {self.dynamics_weight}')
        if self.dynamics_weight > 0 and self.steps_per_episode < 2:
            raise ValueError('dynamics_weight > 0 encodes half of steps_per_episode and predicts '
                             f'the other half: it needs at least 2, got {self.steps_per_episode}')


@dataclass(frozen=True)
class PredictorConfig:
    context: int = 5            # N_c previous episodes
    hidden: int = 128
    gru_size: int = 32
    batch: int = 256
    lr: float = 1e-3
    train_steps: int = 5_000
    updates_per_call: int = 100
    full_windows_only: bool = False  # the paper's: train on episodes N_c.. only

    def __post_init__(self) -> None:
        if self.train_steps % self.updates_per_call:
            raise ValueError('train_steps must be a multiple of updates_per_call')


@dataclass(frozen=True)
class TD3BCConfig:
    """Hyperparameters; defaults are the paper's 1D-Goal values (reference YAML)."""

    hidden: tuple[int, ...] = (256, 256)
    layer_norm: bool = True
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    batch_size: int = 512
    alpha: float = 2.5
    gamma: float = 0.99
    tau: float = 0.005
    policy_freq: int = 2
    policy_noise: float = 0.2   # target smoothing, normalised action units
    noise_clip: float = 0.5
    max_action: float = 1.0     # the task's action bound: the critic's action input and the BC
    #                             penalty are in the task's units, as the paper's alpha assumes
    critic_action_scale: float | None = None  # None: max_action; 1.0: the ablation in [-1, 1]
    pre_tanh_l2: float = 0.0    # weight of the actor's squared pre-tanh output in its loss: it
    #                             keeps the tanh out of saturation, where no gradient (BC's
    #                             included) can bring a parked actor back
    train_steps: int = 100_000  # critic updates
    updates_per_call: int = 500

    def __post_init__(self) -> None:
        if self.pre_tanh_l2 < 0:
            raise ValueError(f'pre_tanh_l2 ({self.pre_tanh_l2}) must be >= 0: a negative weight '
                             'rewards the saturation it is there to prevent')
        if self.updates_per_call % self.policy_freq:
            raise ValueError(f'updates_per_call ({self.updates_per_call}) must be a multiple of '
                             f'policy_freq ({self.policy_freq})')
        if self.train_steps % self.updates_per_call:
            raise ValueError(f'train_steps ({self.train_steps}) must be a multiple of '
                             f'updates_per_call ({self.updates_per_call})')


@dataclass(frozen=True)
class ReBRACConfig(TD3BCConfig):
    """TD3+BC's settings and ReBRAC's critic penalty (Tarasov et al. 2023): the critic's
    target pays critic_beta * |a' - a'_data|^2 (normalised units, as CORL's) for the target
    actor's action at s' where the data's next action is known. ReBRAC's other parts
    (larger batches, deeper LayerNorm critics) are TD3+BC's batch_size and hidden."""

    critic_beta: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.critic_beta < math.inf:
            raise ValueError(f'critic_beta ({self.critic_beta}) must be finite and >= 0')


@dataclass(frozen=True)
class IQLConfig:
    """Hyperparameters; defaults are the IQL paper's for locomotion (expectile 0.7, beta 3)."""

    hidden: tuple[int, ...] = (256, 256)
    layer_norm: bool = True     # on the critic and the value, as TD3+BC's critic
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    batch_size: int = 512
    gamma: float = 0.99
    tau: float = 0.005
    expectile: float = 0.7      # V(s) is this expectile of Q(s, a) over the data's actions
    temperature: float = 3.0    # beta: the actor imitates with weight exp(beta advantage)
    max_weight: float = 100.0   # the weight's cap
    max_action: float = 1.0     # the task's action bound: the critic's action input
    critic_action_scale: float | None = None
    train_steps: int = 100_000  # updates, each of the value, the critic and the actor
    updates_per_call: int = 500

    def __post_init__(self) -> None:
        if not 0 < self.expectile < 1:
            raise ValueError(f'expectile ({self.expectile}) must lie in (0, 1)')
        if self.temperature < 0 or self.max_weight <= 0:
            raise ValueError(f'temperature ({self.temperature}) must be >= 0 and max_weight '
                             f'({self.max_weight}) > 0')
        if self.train_steps % self.updates_per_call:
            raise ValueError(f'train_steps ({self.train_steps}) must be a multiple of '
                             f'updates_per_call ({self.updates_per_call})')


@dataclass(frozen=True)
class TD3Config(OnlineCadence):
    """Hyperparameters; defaults are the reference YAML's point-mass values."""

    n_envs: int = 32
    total_env_steps: int = 100_000  # transitions, summed over envs
    warmup_env_steps: int = 1_600   # transitions with uniform random actions and no updates
    steps_per_iteration: int = 8    # env steps per env between update phases
    update_every: int = 8           # transitions per gradient update (UTD ratio 1/8)
    hidden: tuple[int, ...] = (128, 128)
    lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    policy_freq: int = 2
    expl_noise: float = 0.1         # normalised action units
    expl_noise_clip: float = 0.1
    policy_noise: float = 0.1       # target smoothing, normalised action units
    noise_clip: float = 0.1

    @property
    def warmup_iterations(self) -> int:
        """Iterations of random actions that cover warmup_env_steps (rounded up)."""
        return -(-self.warmup_env_steps // self.transitions_per_iteration)

    @property
    def total_iterations(self) -> int:
        return self.total_env_steps // self.transitions_per_iteration

    @property
    def train_iterations(self) -> int:
        """Calls of `update` after the warmup."""
        return self.total_iterations - self.warmup_iterations


@dataclass(frozen=True)
class BORELConfig:
    latent_dim: int = 4          # d (grid {4, 8})
    hidden: int = 128            # encoder and decoder units (grid {128, 256})
    decoder_layers: int = 2      # (grid {2, 3})
    gru_size: int = 128          # VariBAD's GRU
    beta: float = 1e-4           # KL weight (grid {1e-4 .. 1e-7, 0})
    decode: str = 'reward'       # 'next_obs' (standardised s' - s) where z changes the dynamics
    inference_steps: int = 10    # T: the belief is frozen after the first T steps
    decode_steps: int = 16       # D steps of the episode that every posterior reconstructs
    batch: int = 64              # episodes per update
    lr: float = 1e-3
    train_steps: int = 2_000
    updates_per_call: int = 100

    def __post_init__(self) -> None:
        check_decoder(self)


@dataclass(frozen=True)
class VRNNConfig:
    latent_dim: int = 4          # d (grid {4, 8})
    hidden: int = 128            # units of every layer but the LSTM (grid {128, 256})
    decoder_layers: int = 2      # (grid {2, 3})
    lstm_size: int = 64
    beta: float = 1e-4           # KL weight (grid {1e-4 .. 1e-7, 0})
    decode: str = 'reward'       # 'next_obs' (standardised s' - s) where z changes the dynamics
    encoder_steps: int = 8       # E transitions of an episode the posterior sees in training
    decode_steps: int = 8        # D other transitions of the episode it reconstructs
    batch: int = 16              # deployments per update, each with all its M episodes
    lr: float = 1e-3
    train_steps: int = 2_000
    updates_per_call: int = 100

    def __post_init__(self) -> None:
        check_decoder(self)


@dataclass(frozen=True)
class ContraBARConfig:
    latent_dim: int = 4          # d: the GRU's units, the belief (grid {2, 4, 8})
    hidden: int = 128            # g_enc and f_k units (grid {64, 128, 256})
    encoder_layers: int = 2      # g_enc hidden layers (grid {1, 2})
    lookahead: int = 10          # K classifiers, for e_{t+1} .. e_{t+K}
    inference_steps: int = 10    # T: the belief is frozen after the first T steps
    batch: int = 64              # episodes per update; each is a negative of the others
    lr: float = 1e-3
    train_steps: int = 2_000
    updates_per_call: int = 100

    def __post_init__(self) -> None:
        if self.train_steps % self.updates_per_call:
            raise ValueError('train_steps must be a multiple of updates_per_call')


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that fits COSPA and the baselines on one task's deployments."""

    cpc: CPCConfig = field(default_factory=CPCConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    td3bc: TD3BCConfig = field(default_factory=TD3BCConfig)
    iql: IQLConfig = field(default_factory=IQLConfig)
    rebrac: ReBRACConfig = field(default_factory=ReBRACConfig)
    # Which of them trains every method's policy (Blind, the Oracle, COSPA and the
    # baselines always share one, so that the comparison stays fair).
    policy_learner: str = 'td3bc'
    behaviour: TD3Config = field(default_factory=TD3Config)
    vrnn: VRNNConfig = field(default_factory=VRNNConfig)
    borel: BORELConfig = field(default_factory=BORELConfig)
    contrabar: ContraBARConfig = field(default_factory=ContraBARConfig)
    n_deployments: int = 1000       # recorded when generating a dataset
    # The behaviour policy's exploration noise std per recorded episode, drawn from these
    # (normalised action units); empty: behaviour.expl_noise for every episode. Several levels
    # show CPC more than one way of acting under each z (`training.generate`).
    behaviour_noise_levels: tuple[float, ...] = ()
    seeds: int = 5
    train_fraction: float = 0.8     # by deployment; the rest provide evaluation contexts
    noisy_oracle_p: float = 0.84    # P(z~ = z) of the noisy Oracle
    eval_every: int = 2             # TD3+BC calls between evaluations (learning curves)
    random_phase: bool = False      # paper: every deployment starts at phase 0
    # The code TD3+BC's training states carry: 'inferred', episode i's own code (the paper's),
    # or 'predicted', the predictor's forecast from the episodes before i, which is what the
    # policy is given when it is deployed; or 'z_mean', the mean code of the training episodes
    # that share i's recorded z, an ablation that reads z to measure what the code's spread
    # within one z costs the policy.
    policy_code: str = 'inferred'

    def __post_init__(self) -> None:
        if any(not 0 <= level < math.inf for level in self.behaviour_noise_levels):
            raise ValueError(f'behaviour_noise_levels must be finite and >= 0, got '
                             f'{self.behaviour_noise_levels}')
        if self.policy_learner not in POLICY_LEARNERS:
            raise ValueError(f'policy_learner {self.policy_learner!r} is not one of '
                             f'{POLICY_LEARNERS}')
        if self.policy_code not in POLICY_CODES:
            raise ValueError(f'policy_code {self.policy_code!r} is not one of {POLICY_CODES}')

    @property
    def policy(self) -> TD3BCConfig | IQLConfig | ReBRACConfig:
        """The settings of the policy learner in use."""
        return getattr(self, self.policy_learner)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def with_task_action_units(task: Task, config: PipelineConfig) -> PipelineConfig:
    """The actor acts in [-1, 1]; its BC penalty and critic input are in the task's units."""
    return dataclasses.replace(
        config, td3bc=dataclasses.replace(config.td3bc, max_action=task.max_action),
        iql=dataclasses.replace(config.iql, max_action=task.max_action),
        rebrac=dataclasses.replace(config.rebrac, max_action=task.max_action))
