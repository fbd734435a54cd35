"""Checkpoints of any params pytree plus its config, through orbax, written atomically.

Layout of a checkpoint directory `path/`:
  arrays/        orbax PyTree checkpoint of the leaves, keyed `leaf_00000`, ...
  manifest.json  the key path, shape and dtype of every leaf (to rebuild or check the tree; zero-size leaves,
                 which orbax cannot store, are rebuilt from it alone)
  config.json    the user's config dict
The directory is assembled under a temporary name beside `path` and renamed into place only when complete, so an
interrupted save never leaves a half-written checkpoint under the final name.
"""

import json
import os
import pathlib
import shutil
import tempfile

import jax
import numpy as np
import orbax.checkpoint as ocp

MANIFEST_VERSION = 1


def _path_entry(key) -> list:
    if isinstance(key, jax.tree_util.SequenceKey):
        return ["index", key.idx]
    if isinstance(key, jax.tree_util.DictKey):
        return ["key", key.key if isinstance(key.key, (str, int)) else str(key.key)]
    if isinstance(key, jax.tree_util.GetAttrKey):
        return ["attr", key.name]
    if isinstance(key, jax.tree_util.FlattenedIndexKey):
        return ["index", key.key]
    raise TypeError(f"unsupported pytree key {key!r}")


def _leaf_name(i: int) -> str:
    return f"leaf_{i:05d}"


def _as_array(leaf, where: str) -> np.ndarray:
    if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
        raise TypeError(f"checkpoint leaf {where} is a typed PRNG key; store jax.random.key_data(key) instead")
    return np.asarray(leaf)


def save(path, tree, config: dict) -> None:
    """Save `tree` (any pytree of arrays/scalars) and the JSON-serialisable `config` under directory `path`."""
    path = pathlib.Path(path).absolute()
    try:
        config_text = json.dumps(config, indent=2, sort_keys=True)
    except TypeError as err:
        raise TypeError(f"checkpoint config must be JSON-serialisable: {err}") from None
    leaves_with_paths = jax.tree_util.tree_flatten_with_path(tree)[0]
    arrays, manifest = {}, []
    for i, (key_path, leaf) in enumerate(leaves_with_paths):
        where = jax.tree_util.keystr(key_path)
        array = _as_array(leaf, where)
        if array.size:  # orbax refuses zero-size arrays: those live in the manifest alone
            arrays[_leaf_name(i)] = array
        manifest.append({"path": [_path_entry(k) for k in key_path], "keystr": where,
                         "shape": list(array.shape), "dtype": str(array.dtype)})
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.saving-"))
    try:
        ocp.PyTreeCheckpointer().save(staging / "arrays", arrays)
        (staging / "manifest.json").write_text(json.dumps({"version": MANIFEST_VERSION, "leaves": manifest}))
        (staging / "config.json").write_text(config_text)
        trash = None
        if path.exists():
            trash = pathlib.Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.old-"))
            os.replace(path, trash / "old")
        os.replace(staging, path)
        if trash is not None:
            shutil.rmtree(trash)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _nest(manifest: list, leaves: list):
    """Rebuild nested dicts (and lists for sequence indices) from the stored key paths."""
    if len(manifest) == 1 and not manifest[0]["path"]:
        return leaves[0]
    root: dict = {}
    for entry, leaf in zip(manifest, leaves):
        node = root
        keys = [k for _, k in entry["path"]]
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = leaf

    def listify(node):
        if not isinstance(node, dict):
            return node
        node = {k: listify(v) for k, v in node.items()}
        if node and all(isinstance(k, int) for k in node) and sorted(node) == list(range(len(node))):
            return [node[i] for i in range(len(node))]
        return node

    return listify(root)


def restore(path, like=None):
    """Load `(tree, config)` from `path`.

    With `like` (a pytree of the same structure, e.g. freshly initialised params) the result has `like`'s
    structure and every leaf is checked against it: a different number of leaves, key path, shape or dtype raises a
    ValueError naming the leaf. Without `like`, nested dicts/lists of numpy arrays come back.
    """
    path = pathlib.Path(path).absolute()
    if not (path / "manifest.json").exists():
        raise FileNotFoundError(f"no checkpoint at {path} (missing manifest.json)")
    manifest = json.loads((path / "manifest.json").read_text())["leaves"]
    config = json.loads((path / "config.json").read_text())
    stored = ocp.PyTreeCheckpointer().restore(path / "arrays")
    leaves = [np.asarray(stored[_leaf_name(i)]) if _leaf_name(i) in stored
              else np.zeros(entry["shape"], np.dtype(entry["dtype"])) for i, entry in enumerate(manifest)]
    if like is None:
        return _nest(manifest, leaves), config
    like_with_paths, treedef = jax.tree_util.tree_flatten_with_path(like)
    if len(like_with_paths) != len(manifest):
        raise ValueError(
            f"checkpoint {path} has {len(manifest)} leaves but the `like` tree has {len(like_with_paths)}: it was "
            "saved from a different structure or config")
    for (key_path, ref), entry, leaf in zip(like_with_paths, manifest, leaves):
        where = jax.tree_util.keystr(key_path)
        ref = _as_array(ref, where) if not hasattr(ref, "shape") else ref
        if where != entry["keystr"]:
            raise ValueError(f"checkpoint {path}: leaf {entry['keystr']} is stored where `like` has {where}")
        if tuple(ref.shape) != leaf.shape:
            raise ValueError(
                f"checkpoint {path}: leaf {where} has shape {leaf.shape}, expected {tuple(ref.shape)} "
                "(checkpoint from another config?)")
        if np.dtype(ref.dtype) != leaf.dtype:
            raise ValueError(f"checkpoint {path}: leaf {where} has dtype {leaf.dtype}, expected {ref.dtype}")
    return jax.tree_util.tree_unflatten(treedef, leaves), config
