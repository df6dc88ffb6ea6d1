"""Networks of both agents (paper Appendix B, Figure 8), with PyTorch's default initialisation.

- Policy agent: an MLP 256-256 actor with a tanh-Gaussian head, and twin MLP 256-256 critics.
- Reward agent: `Linear(in, 256)`, three residual blocks `y = relu(fc2(relu(fc1(x))) + x)`,
  then `Linear(256, 128)` with ReLU, then the heads. No activation after the first Linear.
The log-std head is squashed to [-5, 2]: `log_std = -5 + 0.5·7·(tanh(raw) + 1)`.
Twin critics are one `nn.vmap`-ed module, so both Q networks run as one batched matmul.

`dtype` is the dtype of the trunks' computation (the `compute_dtype` setting). The parameters
stay float32; with `bfloat16`, each trunk layer casts its input and kernel, so the hidden
activations (and their gradients) are stored in bfloat16. The output layers (Q-value, mean,
log-std) compute in float32, so every loss, log-probability and target is float32.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from relara_jax.normalization import normalize, running_stats

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def _torch_uniform(fan_in: int):
    bound = 1.0 / np.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class TorchDense(nn.Module):
    """`nn.Linear` as PyTorch initialises it: weight and bias ~ U(±1/sqrt(fan_in))."""

    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", _torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        return x.astype(self.dtype) @ kernel.astype(self.dtype) + bias.astype(self.dtype)


def _norm(x, layer_norm: bool, dtype, name: str | None = None):
    """LayerNorm (scale and bias, float32 parameters) where `layer_norm` is set, else `x`."""
    return nn.LayerNorm(dtype=dtype, name=name)(x) if layer_norm else x


class MLPTrunk(nn.Module):
    hidden: Sequence[int] = (256, 256)
    dtype: jnp.dtype = jnp.float32
    layer_norm: bool = False  # LayerNorm between each Linear and its ReLU

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(_norm(TorchDense(width, self.dtype)(x), self.layer_norm, self.dtype))
        return x


class ResidualBlock(nn.Module):
    width: int = 256
    dtype: jnp.dtype = jnp.float32
    layer_norm: bool = False  # LayerNorm after fc1 and after fc2, before the ReLUs and the skip

    @nn.compact
    def __call__(self, x):
        ln = self.layer_norm
        hidden = nn.relu(_norm(TorchDense(self.width, self.dtype, name="fc1")(x), ln, self.dtype, "norm1"))
        out = _norm(TorchDense(self.width, self.dtype, name="fc2")(hidden), ln, self.dtype, "norm2")
        return nn.relu(out + x.astype(self.dtype))


class ResidualTrunk(nn.Module):
    """The reward agent's trunk: Linear(in, 256), 3 residual blocks, Linear(256, 128) + ReLU."""

    width: int = 256
    blocks: int = 3
    out: int = 128
    dtype: jnp.dtype = jnp.float32
    layer_norm: bool = False  # in every block and before the last ReLU

    @nn.compact
    def __call__(self, x):
        x = TorchDense(self.width, self.dtype)(x)
        for _ in range(self.blocks):
            x = ResidualBlock(self.width, self.dtype, self.layer_norm)(x)
        return nn.relu(_norm(TorchDense(self.out, self.dtype)(x), self.layer_norm, self.dtype))


class GaussianActor(nn.Module):
    """A trunk followed by mean and squashed log-std heads."""

    trunk: nn.Module
    action_size: int

    @nn.compact
    def __call__(self, obs):
        h = self.trunk(obs)
        mean = TorchDense(self.action_size, name="mean")(h)  # the heads compute in float32
        raw_log_std = TorchDense(self.action_size, name="log_std")(h)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw_log_std) + 1.0)
        return mean, log_std


class QNetwork(nn.Module):
    trunk: nn.Module

    @nn.compact
    def __call__(self, obs, action):
        # the output layer computes in float32: a bfloat16 Q-value near 80 resolves only 0.5
        return TorchDense(1)(self.trunk(jnp.concatenate([obs, action], axis=-1)))[..., 0]


# The lifted class is made once, at import. `nn.vmap` of a class makes a new subclass per call,
# and flax's dataclass transform edits the base class's `__dataclass_fields__` while it does so,
# so two threads tracing critics at once (the compile-ahead pools of the benchmarks and studies)
# could fail with `KeyError: 'parent'` or "dictionary changed size during iteration".
_VmappedQNetwork = nn.vmap(
    QNetwork,
    variable_axes={"params": 0},
    split_rngs={"params": True},
    in_axes=None,
    out_axes=0,
    axis_size=2,
)


class TwinQ(nn.Module):
    """Two independent Q networks; returns Q-values of shape (2, batch)."""

    trunk_factory: Callable[[], nn.Module]

    @nn.compact
    def __call__(self, obs, action):
        return _VmappedQNetwork(self.trunk_factory())(obs, action)


@dataclasses.dataclass(frozen=True)
class TanhGaussian:
    """The squashed Gaussian policy head, rescaled to `[low, high]`."""

    low: np.ndarray
    high: np.ndarray

    @property
    def scale(self):
        return jnp.asarray((self.high - self.low) / 2.0, jnp.float32)

    @property
    def bias(self):
        return jnp.asarray((self.high + self.low) / 2.0, jnp.float32)

    def sample(self, mean, log_std, key):
        """A reparameterised sample and its log-probability, with the tanh correction."""
        std = jnp.exp(log_std)
        x = mean + std * jax.random.normal(key, mean.shape)
        y = jnp.tanh(x)
        gauss = -0.5 * ((x - mean) / std) ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
        log_prob = jnp.sum(gauss - jnp.log(self.scale * (1.0 - y**2) + 1e-6), axis=-1)
        return y * self.scale + self.bias, log_prob

    def mode(self, mean):
        return jnp.tanh(mean) * self.scale + self.bias

    def uniform(self, key, shape):
        return jax.random.uniform(key, tuple(shape) + self.low.shape, jnp.float32, self.low, self.high)


@dataclasses.dataclass(frozen=True)
class AgentNetworks:
    """The actor and twin critic of one agent, and its action head."""

    actor: nn.Module
    critic: nn.Module
    head: TanhGaussian
    obs_size: int

    @property
    def action_size(self) -> int:
        return int(self.head.low.shape[0])

    def init(self, key):
        key_actor, key_critic = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_size))
        action = jnp.zeros((1, self.action_size))
        return self.actor.init(key_actor, obs), self.critic.init(key_critic, obs, action)

    def sample(self, actor_params, obs, key):
        mean, log_std = self.actor.apply(actor_params, obs)
        return self.head.sample(mean, log_std, key)

    def mode(self, actor_params, obs):
        return self.head.mode(self.actor.apply(actor_params, obs)[0])


def policy_agent_networks(
    obs_size: int, low, high, hidden: Sequence[int] = (256, 256), dtype: jnp.dtype = jnp.float32,
    critic_layer_norm: bool = False,
) -> AgentNetworks:
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    hidden = tuple(hidden)
    return AgentNetworks(
        actor=GaussianActor(MLPTrunk(hidden, dtype), int(low.shape[0])),
        critic=TwinQ(lambda: MLPTrunk(hidden, dtype, critic_layer_norm)),
        head=TanhGaussian(low, high),
        obs_size=obs_size,
    )


def reward_agent_networks(
    obs_size: int, reward_scale: float = 1.0, width: int = 256, blocks: int = 3, dtype: jnp.dtype = jnp.float32,
    critic_layer_norm: bool = False,
) -> AgentNetworks:
    """The reward agent proposes one suggested reward in [-reward_scale, reward_scale]."""
    low, high = np.full((1,), -reward_scale, np.float32), np.full((1,), reward_scale, np.float32)
    return AgentNetworks(
        actor=GaussianActor(ResidualTrunk(width, blocks, dtype=dtype), 1),
        critic=TwinQ(lambda: ResidualTrunk(width, blocks, dtype=dtype, layer_norm=critic_layer_norm)),
        head=TanhGaussian(low, high),
        obs_size=obs_size,
    )


@dataclasses.dataclass(frozen=True)
class Normalized:
    """An agent's networks behind the run's observation normaliser (`normalize_obs=true`), as
    evaluation drives them: the actor's parameters are `{"net": ..., "obs_norm": RunningStats}`,
    and the first `obs_size` inputs (the observation; the reward agent's action stays raw) are
    normalised before the networks see them. Training normalises its inputs itself."""

    inner: AgentNetworks
    obs_size: int

    @property
    def head(self) -> TanhGaussian:
        return self.inner.head

    @property
    def action_size(self) -> int:
        return self.inner.action_size

    def inputs(self, stats, x):
        return jnp.concatenate([normalize(stats, x[..., : self.obs_size]), x[..., self.obs_size:]], axis=-1)

    def init(self, key):
        actor_params, critic_params = self.inner.init(key)
        return {"net": actor_params, "obs_norm": running_stats((self.obs_size,))}, critic_params

    def sample(self, actor_params, obs, key):
        return self.inner.sample(actor_params["net"], self.inputs(actor_params["obs_norm"], obs), key)

    def mode(self, actor_params, obs):
        return self.inner.mode(actor_params["net"], self.inputs(actor_params["obs_norm"], obs))
