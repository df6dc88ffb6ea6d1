"""The Hydra configs of the trainer (`config.yaml` and its groups)."""

import importlib.resources


def presets() -> list[str]:
    """The names of the preset group (`preset=<name>`), one per `preset/<name>.yaml`."""
    return sorted(p.name.removesuffix(".yaml") for p in importlib.resources.files(__name__ + ".preset").iterdir()
                  if p.name.endswith(".yaml"))
