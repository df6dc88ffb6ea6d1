"""The Hydra configs of the trainer (`config.yaml` and its groups)."""

import importlib.resources


def choices(group: str) -> list[str]:
    """The names of a config group (`<group>=<name>`), one per `<group>/<name>.yaml`."""
    return sorted(p.name.removesuffix(".yaml") for p in importlib.resources.files(f"{__name__}.{group}").iterdir()
                  if p.name.endswith(".yaml"))


def presets() -> list[str]:
    """The names of the preset group (`preset=<name>`)."""
    return choices("preset")
