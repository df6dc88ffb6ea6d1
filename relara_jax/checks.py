"""The refusal every setting gets when it cannot run: `ConfigError`, one line that names the
problem and the valid choices, and the checks the config and each algorithm's settings share."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration that cannot run; the message is one line that names the problem."""


POSITIVE_INT = (lambda v: isinstance(v, int) and v > 0, "a positive integer")
POSITIVE = (lambda v: v > 0, "positive")
NON_NEGATIVE = (lambda v: v >= 0, "non-negative")
UNIT = (lambda v: 0 <= v <= 1, "in [0, 1]")


def check_numbers(rules) -> None:
    """Each (key, value, (test, what)): a real number (not a bool, not NaN) passing `test`."""
    for key, value, (ok, what) in rules:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value or not ok(value):
            raise ConfigError(f"{key} must be {what}, got {value!r}")


def check_widths(key: str, widths) -> None:
    if not widths or any(isinstance(w, bool) or not isinstance(w, int) or w <= 0 for w in widths):
        raise ConfigError(f"{key} must be a list of positive integers, got {list(widths)}")


def check_buffer(prefix: str, buffer_size: int, batch_size: int, num_envs: int) -> None:
    """A replay buffer holds whole inserts of `num_envs` rows, and a batch must fit in it."""
    capacity = (buffer_size // num_envs) * num_envs
    if capacity == 0:
        raise ConfigError(f"{prefix}.buffer_size ({buffer_size}) is smaller than num_envs ({num_envs})")
    if batch_size > capacity:
        raise ConfigError(f"{prefix}.batch_size ({batch_size}) is larger than its buffer ({capacity} transitions)")


def check_section(name: str, section, rules: dict) -> None:
    """An algorithm's settings: each field of `rules` (every value of a swept tuple) passes its
    rule, and `hidden` lists positive widths."""
    for field, rule in rules.items():
        value = getattr(section, field)
        check_numbers((f"{name}.{field}", v, rule) for v in (value if isinstance(value, tuple) else (value,)))
    check_widths(f"{name}.hidden", section.hidden)
