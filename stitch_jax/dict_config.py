"""`DictConfig`: the JSON round trip shared by the settings dataclasses (DiffusionConfig, PPOConfig)."""

import dataclasses
import json


class DictConfig:
    """Mixin for frozen dataclasses of settings: `to_dict` (tuples as lists, JSON-ready), `from_dict` (unknown
    keys are a ValueError naming them; missing keys take the defaults), `from_json` and `replace`."""

    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict):
        if not isinstance(d, dict):
            raise TypeError(f"{cls.__name__}.from_dict expects a dict, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {unknown}; known fields are {sorted(known)}")
        return cls(**d)

    @classmethod
    def from_json(cls, path):
        """Read a JSON object of fields."""
        with open(path) as f:
            return cls.from_dict(json.load(f))

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)
