"""Lazy attribute loading for package namespaces (PEP 562), so `import stitch_jax` stays fast."""

import importlib


def lazy_namespace(package: str, names: dict[str, str]):
    """Return `(__getattr__, __dir__)` resolving `names[attr]` (a submodule) on first access.

    An entry whose submodule has the attribute's own name and no such attribute (`"toy": "toy"`) is the module.
    """

    def __getattr__(attr):
        if attr not in names:
            raise AttributeError(f"module {package!r} has no attribute {attr!r}")
        module = importlib.import_module(f"{package}.{names[attr]}")
        if names[attr] == attr and not hasattr(module, attr):
            return module
        return getattr(module, attr)

    def __dir__():
        return sorted(names)

    return __getattr__, __dir__
