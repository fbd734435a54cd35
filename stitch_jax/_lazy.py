"""Lazy attribute loading for package namespaces (PEP 562), so `import stitch_jax` stays fast."""

import importlib


def lazy_namespace(package: str, names: dict[str, str]):
    """Return `(__getattr__, __dir__)` resolving `names[attr]` (a submodule) on first access."""

    def __getattr__(attr):
        if attr not in names:
            raise AttributeError(f"module {package!r} has no attribute {attr!r}")
        return getattr(importlib.import_module(f"{package}.{names[attr]}"), attr)

    def __dir__():
        return sorted(names)

    return __getattr__, __dir__
