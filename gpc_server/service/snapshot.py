"""Estimator snapshots: an estimator's whole state as plain data, so a restart skips the replay.

`capture(estimator)` walks the estimator's attributes and writes them as msgpack of plain data;
`restore(fresh, blob)` writes them back into a fresh estimator of the same method, built from
the same run meta and config. What may appear in the state (anything else raises
`NotSnapshotable`, and the fleet falls back to replaying its log):

- None, bool, int (any size), float (IEEE double, bit-exact), str, bytes;
- numpy arrays and scalars of a numeric or bool dtype (raw little/big-endian bytes, bit-exact);
  a list of same-shape arrays is stored as one stacked array;
- list, tuple, set, frozenset, dict, OrderedDict, Counter and defaultdict of int, float, list,
  dict, set or str (insertion order kept);
- dataclass instances of GPC's own packages (`gpc_server`, `graph`, `api`), field by field;
- pydantic models of GPC's own packages, as their JSON (checked to round-trip equal);
- a numpy `Generator` over PCG64, as its bit-generator state (a dict of ints);
- at the top level only, a pydantic model (the method's meta and config sections): not stored,
  the fresh estimator's own value is kept, and the snapshot's `fingerprint` (method, meta,
  config, GPC version) must match for the snapshot to be used at all.

Nothing is unpickled: decoding builds only the types above, and a class named in the data is
looked up only among dataclasses and pydantic models of those packages. Because floats and
arrays round-trip bit for bit and containers keep their order, an estimator restored from a
snapshot taken after N events and fed events N+1... reaches bit-identical estimates to one that
was fed all of them (tests/service/test_service_snapshot.py).

Beyond plain data, three things are handled explicitly:

- a `graph.fleet_graph.FleetGraph` (the iSAM2 graph methods `odom-range`, `odom-range-icp`,
  `gpc`) is stored as its config, the plain-data state of its last *rebase* and the journal of
  the public calls since (`graph/graph_state.py`): every `graph.rebase_every_factors` new
  factors the live graph rebuilds its iSAM2 fresh from that state, so `FleetGraph.from_state`
  rebuilds the same graph, bit for bit, and a restore re-issues only the calls since (gtsam
  4.3's Python binding has no serialisation of ISAM2, and a batch rebuild of a graph that grew
  incrementally does not reproduce its partial (wildfire) updates and relinearisation history:
  the rebase makes the live graph one that a batch rebuild reproduces). A graph that never
  rebased (a factor without a plain form, e.g. RSSI) is stored as its whole journal;
- objects of `_IN_PLACE` (the `gpc` front-end) are restored into the fresh estimator's own
  instance: the attributes listed there (torch model, callables bound to the estimator) are
  the fresh one's, the random generators of `_KEPT_GENERATORS` get the stored stream position;
  CPU torch tensors (keyframe latents) are stored as raw bytes;
- a dataclass instance (or in-place object) held in two places is stored once and is one
  object again after the restore.

What is still not snapshot-able (full replay, said in the fleet's status): other GTSAM objects
(the `vio-uwb-clsr` baseline's fixed-lag smoother), `ccm-slam`'s place recognition server,
the KISS-ICP pipeline (`fusion.odometry_source` `kiss-icp`), open3d scenes. The scan odometry of
`scan-icp` (the default) is plain data: its local map and the map's prepared target are arrays.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import threading
from collections import Counter, OrderedDict, defaultdict
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel

from api.errors import GPCError
from gpc_server.config import GPCConfig
from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph
from graph.types import StepPackets

FORMAT = 1
_PACKAGES = ("gpc_server.", "graph.", "api.", "frontend_model.")
# Objects restored IN PLACE into the fresh estimator's own instance: these attributes are not
# stored but kept from it (a torch model, callables bound to the fresh estimator, the config the
# fresh one was built with); the rest is stored like a dataclass's fields.
_IN_PLACE: dict[str, frozenset[str]] = {
    "gpc_server.frontend.pipeline:GPCFrontEnd": frozenset(
        {"cfg", "settings", "model", "variant", "frame_of", "estimates", "calibrator"}
    ),
}
# ... but the random generators of such a kept attribute advance: stored, and set on the fresh
# one's (the calibrator's Gumbel noise of eq. (8): a fresh generator would draw other noise)
_KEPT_GENERATORS: dict[str, dict[str, tuple[str, ...]]] = {
    "gpc_server.frontend.pipeline:GPCFrontEnd": {"calibrator": ("generator", "rng")},
}
_TENSOR_DTYPES = frozenset({"float16", "float32", "float64", "int32", "int64", "bool"})
# per capture / restore: id(object) -> number of the dataclass instances seen, so an instance
# held in two places (one scan keyframe in two lists) is one instance again after the restore
_memo = threading.local()
_FACTORIES: dict[str, Any] = {
    "int": int,
    "float": float,
    "list": list,
    "dict": dict,
    "set": set,
    "str": str,
}
_MAPS: dict[str, type] = {"dict": dict, "OrderedDict": OrderedDict, "Counter": Counter}
_INT64 = 1 << 63


class NotSnapshotable(GPCError):
    """The estimator's state holds something that is not plain data (the message says where)."""


def fingerprint(method: str, meta_json: str, cfg: GPCConfig) -> str:
    """What a snapshot was taken under: a snapshot is used only where this matches."""
    try:
        gpc_version = version("gpc")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        gpc_version = "unknown"
    doc = {
        "format": FORMAT,
        "gpc": gpc_version,
        "method": method,
        "meta": json.loads(meta_json),
        "config": cfg.model_dump(mode="json", exclude={"server"}),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def capture(estimator: Any) -> bytes:
    """The estimator's state as msgpack bytes; raises NotSnapshotable."""
    attrs: dict[str, Any] = {}
    _memo.encoded = {}
    _memo.keep = []  # the memo holds ids: keep the objects alive until the capture ends
    try:
        for name, value in vars(estimator).items():
            if isinstance(value, BaseModel):
                attrs[name] = {"__fresh__": True}
            elif _qualname(type(value)) in _IN_PLACE:
                attrs[name] = _encode_in_place(value, name)
            else:
                attrs[name] = _encode(value, name)
    finally:
        _memo.encoded, _memo.keep = {}, []
    doc = {"format": FORMAT, "class": _qualname(type(estimator)), "attrs": attrs}
    return msgpack.packb(doc, use_bin_type=True)


def restore(fresh: Any, blob: bytes) -> Any:
    """`fresh` (a new estimator of the snapshot's method) with the snapshot's state."""
    doc = _unpack(blob)
    if doc.get("format") != FORMAT or doc.get("class") != _qualname(type(fresh)):
        raise NotSnapshotable(
            f"snapshot of {doc.get('class')!r} (format {doc.get('format')}) does not fit a "
            f"{_qualname(type(fresh))} (format {FORMAT})"
        )
    attrs = doc["attrs"]
    missing = set(vars(fresh)) - set(attrs)  # more may be there: attributes set lazily
    if missing:
        raise NotSnapshotable(
            f"the snapshot lacks the estimator's attributes {sorted(missing)}: the code changed "
            "since it was taken"
        )
    _memo.decoded = {}
    try:
        state = {
            name: _decode_in_place(getattr(fresh, name, None), value)
            if isinstance(value, dict) and "__inplace__" in value
            else _decode(value)
            for name, value in attrs.items()
            if not (isinstance(value, dict) and value.get("__fresh__") is True)
        }
    except (KeyError, TypeError, ValueError, AttributeError, ImportError) as exc:
        raise NotSnapshotable(
            f"the snapshot does not decode ({type(exc).__name__}: {exc})"
        ) from None
    finally:
        _memo.decoded = {}
    for name, value in state.items():
        setattr(fresh, name, value)
    return fresh


# --- encoding --------------------------------------------------------------------------------


def _encode(obj: Any, path: str) -> Any:
    if isinstance(obj, np.ndarray | np.generic):  # first: np.float64 is also a float
        return _encode_array(obj, path)
    if obj is None or type(obj) in (bool, str, bytes, float):
        return obj
    if type(obj) is int:
        return obj if -_INT64 <= obj < _INT64 else {"__int__": str(obj)}
    if isinstance(obj, list):
        return _encode_list(obj, path)
    if isinstance(obj, tuple) and type(obj) is tuple:
        return {"__tuple__": [_encode(v, f"{path}[{i}]") for i, v in enumerate(obj)]}
    if isinstance(obj, set | frozenset):
        kind = "frozenset" if isinstance(obj, frozenset) else "set"
        return {"__set__": kind, "items": [_encode(v, f"{path}{{}}") for v in obj]}
    if isinstance(obj, dict):
        return _encode_map(obj, path)
    if isinstance(obj, np.random.Generator):
        state = obj.bit_generator.state
        if state.get("bit_generator") != "PCG64":
            raise NotSnapshotable(f"{path}: a {state.get('bit_generator')} generator")
        return {"__rng__": _encode(state, path)}
    if isinstance(obj, BaseModel):
        return _encode_model(obj, path)
    if type(obj) is FleetGraph:
        return _encode_graph(obj, path)
    if type(obj).__module__ == "torch" and type(obj).__name__ == "Tensor":
        return _encode_tensor(obj, path)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        _check_own(cls, path)
        seen = _memo.encoded.get(id(obj))
        if seen is not None:
            return {"__ref__": seen}
        _memo.encoded[id(obj)] = number = len(_memo.encoded)
        _memo.keep.append(obj)
        values = (
            vars(obj)
            if hasattr(obj, "__dict__")
            else {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        )
        if isinstance(obj, StepPackets):  # fits that read the ranges share their arrays:
            values = {k: v for k, v in values.items() if not _shared_fit(obj, k, v)}  # kept once
        fields = {k: _encode(v, f"{path}.{k}") for k, v in values.items()}
        return {"__dc__": _qualname(cls), "id": number, "fields": fields}
    raise NotSnapshotable(f"{path} is a {_qualname(type(obj))}, which is not plain data")


def _shared_fit(packets: StepPackets, name: str, value: Any) -> bool:
    """A fit field that is its range field's own array: not stored, and restored as the same
    array again (`StepPackets.__post_init__` shares the range arrays when the field is unset)."""
    own = {"fit_range_m": packets.range_m, "fit_range_sigma_m": packets.range_sigma_m}
    return name in own and value is own[name]


def _encode_array(obj: np.ndarray | np.generic, path: str) -> dict[str, Any]:
    arr = np.asarray(obj)
    if arr.dtype.kind not in "biufc":
        raise NotSnapshotable(f"{path}: an array of dtype {arr.dtype}")
    tag = "__nd__" if isinstance(obj, np.ndarray) else "__np__"
    return {
        tag: arr.dtype.str,
        "shape": list(arr.shape),
        "data": np.ascontiguousarray(arr).tobytes(),
    }


def _encode_list(obj: list[Any], path: str) -> Any:
    first = obj[0] if obj else None
    if (
        len(obj) > 1
        and isinstance(first, np.ndarray)
        and all(
            type(v) is np.ndarray and v.shape == first.shape and v.dtype == first.dtype for v in obj
        )
    ):
        return {"__ndlist__": _encode_array(np.stack(obj), path)}
    return [_encode(v, f"{path}[{i}]") for i, v in enumerate(obj)]


def _encode_map(obj: dict[Any, Any], path: str) -> dict[str, Any]:
    items = [[_encode(k, f"{path} key"), _encode(v, f"{path}[{k!r}]")] for k, v in obj.items()]
    if isinstance(obj, defaultdict):
        factory = obj.default_factory
        name = next((n for n, f in _FACTORIES.items() if f is factory), None)
        if name is None:
            raise NotSnapshotable(f"{path}: a defaultdict of {factory!r}")
        return {"__map__": "defaultdict", "default": name, "items": items}
    kind = next((n for n, t in _MAPS.items() if type(obj) is t), None)
    if kind is None:
        raise NotSnapshotable(f"{path} is a {_qualname(type(obj))}")
    return {"__map__": kind, "items": items}


def _encode_in_place(obj: Any, path: str) -> dict[str, Any]:
    """A top-level object of `_IN_PLACE`: its stored fields, restored into the fresh one's."""
    seen = _memo.encoded.get(id(obj))
    if seen is not None:  # `GPCEstimator.frontend` is `GraphEstimator._frontend`
        return {"__ref__": seen}
    _memo.encoded[id(obj)] = number = len(_memo.encoded)
    _memo.keep.append(obj)
    name = _qualname(type(obj))
    fields = {
        k: _encode(v, f"{path}.{k}") for k, v in vars(obj).items() if k not in _IN_PLACE[name]
    }
    generators = {
        f"{attr}.{g}": _encode_generator(getattr(getattr(obj, attr), g), f"{path}.{attr}.{g}")
        for attr, names in _KEPT_GENERATORS.get(name, {}).items()
        for g in names
    }
    return {"__inplace__": name, "id": number, "fields": fields, "generators": generators}


def _encode_generator(gen: Any, path: str) -> Any:
    """A numpy PCG64 generator's or a torch CPU generator's state (the exact stream position)."""
    if isinstance(gen, np.random.Generator):
        return _encode(gen, path)
    if type(gen).__module__ in ("torch", "torch._C") and type(gen).__name__ == "Generator":
        if gen.device.type != "cpu":
            raise NotSnapshotable(f"{path}: a torch generator on {gen.device}")
        return {"__torch_generator__": gen.get_state().numpy().tobytes()}
    raise NotSnapshotable(f"{path} is a {_qualname(type(gen))}, not a random generator")


def _encode_tensor(obj: Any, path: str) -> dict[str, Any]:
    """A CPU torch tensor without autograd as its raw bytes (bit-exact, like an array)."""
    dtype = str(obj.dtype).removeprefix("torch.")
    if dtype not in _TENSOR_DTYPES or obj.device.type != "cpu" or obj.requires_grad:
        raise NotSnapshotable(
            f"{path}: a {dtype} tensor on {obj.device} (grad {obj.requires_grad})"
        )
    return {"__tensor__": _encode_array(obj.detach().numpy(), path)}


def _encode_graph(graph: FleetGraph, path: str) -> dict[str, Any]:
    """An iSAM2 fleet graph as its config, the plain-data state of its last rebase (if any) and
    the journal since: the calls made after that state, in order."""
    journal = [_encode(entry, f"{path}.journal[{i}]") for i, entry in enumerate(graph.journal())]
    base = graph.base_state()
    return {
        "__graph__": _encode_model(graph.config, f"{path}.config"),
        "base": None if base is None else _encode(base, f"{path}.base"),
        "journal": journal,
    }


def _encode_model(obj: BaseModel, path: str) -> dict[str, Any]:
    cls = type(obj)
    _check_own(cls, path)
    text = obj.model_dump_json()
    if cls.model_validate_json(text) != obj:
        raise NotSnapshotable(f"{path}: a {cls.__name__} that does not round-trip through JSON")
    return {"__pd__": _qualname(cls), "json": text}


# --- decoding --------------------------------------------------------------------------------


def _unpack(blob: bytes) -> dict[str, Any]:
    def refuse_ext(code: int, data: bytes) -> Any:
        raise NotSnapshotable(f"msgpack extension type {code} in a snapshot")

    try:
        doc = msgpack.unpackb(blob, raw=False, ext_hook=refuse_ext, strict_map_key=True)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise NotSnapshotable(f"the snapshot is not valid msgpack ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("attrs"), dict):
        raise NotSnapshotable("the snapshot is not a map with `attrs`")
    return doc


def _decode(obj: Any) -> Any:
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__int__" in obj:
        return int(obj["__int__"])
    if "__nd__" in obj or "__np__" in obj:
        return _decode_array(obj)
    if "__ndlist__" in obj:
        return [row.copy() for row in _decode_array(obj["__ndlist__"])]
    if "__tuple__" in obj:
        return tuple(_decode(v) for v in obj["__tuple__"])
    if "__set__" in obj:
        items = (_decode(v) for v in obj["items"])
        return frozenset(items) if obj["__set__"] == "frozenset" else set(items)
    if "__map__" in obj:
        return _decode_map(obj)
    if "__rng__" in obj:
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = _decode(obj["__rng__"])
        return rng
    if "__graph__" in obj:
        return _decode_graph(obj)
    if "__ref__" in obj:
        return _memo.decoded[obj["__ref__"]]
    if "__tensor__" in obj:
        import torch  # only a `gpc` front-end's snapshot holds tensors

        # cloned: torch's own allocation (its alignment), as the tensor that was stored
        return torch.from_numpy(_decode_array(obj["__tensor__"])).clone()
    if "__pd__" in obj:
        model = _own_class(obj["__pd__"])
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise NotSnapshotable(f"{obj['__pd__']} is not a pydantic model")
        return model.model_validate_json(obj["json"])
    if "__dc__" in obj:
        cls = _own_class(obj["__dc__"])
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            raise NotSnapshotable(f"{obj['__dc__']} is not a dataclass")
        inst = object.__new__(cls)
        _memo.decoded[obj["id"]] = inst
        for k, v in obj["fields"].items():
            object.__setattr__(inst, k, _decode(v))
        if isinstance(inst, StepPackets):  # its arrays go to compiled code unchecked: recheck
            inst.__post_init__()
        return inst
    raise NotSnapshotable(f"unknown snapshot node with keys {sorted(obj)[:5]}")


def _decode_in_place(target: Any, obj: dict[str, Any]) -> Any:
    """Write the stored fields into the fresh estimator's own instance of an `_IN_PLACE` type."""
    name = obj["__inplace__"]
    if name not in _IN_PLACE or _qualname(type(target)) != name:
        raise NotSnapshotable(f"a stored {name} where the fresh estimator has a {type(target)}")
    _memo.decoded[obj["id"]] = target
    for k, v in obj["fields"].items():
        if k in _IN_PLACE[name] or k.startswith("__"):
            raise NotSnapshotable(f"{name}.{k} may not be restored from a snapshot")
        setattr(target, k, _decode(v))
    kept = _KEPT_GENERATORS.get(name, {})
    for key, state in obj["generators"].items():
        attr, _, g = key.partition(".")
        if g not in kept.get(attr, ()):
            raise NotSnapshotable(f"{name}.{key} is not a generator kept from a fresh estimator")
        gen = getattr(getattr(target, attr), g)
        if isinstance(gen, np.random.Generator):
            gen.bit_generator.state = _decode(state).bit_generator.state
        else:
            import torch

            gen.set_state(
                torch.frombuffer(bytearray(state["__torch_generator__"]), dtype=torch.uint8)
            )
    return target


def _decode_graph(obj: dict[str, Any]) -> FleetGraph:
    """Replay the journal on a fresh graph: the same calls in the same order, the same iSAM2."""
    config = _decode(obj["__graph__"])
    if not isinstance(config, GraphConfig):
        raise NotSnapshotable("a fleet graph whose config is not a GraphConfig")
    entries = _decode(obj["journal"])
    if not isinstance(entries, list) or not all(
        isinstance(e, tuple) and len(e) in (3, 4) and isinstance(e[1], tuple) for e in entries
    ):
        raise NotSnapshotable("a fleet graph journal that is not a list of call entries")
    base = _decode(obj.get("base"))
    if base is not None and not isinstance(base, dict):
        raise NotSnapshotable("a fleet graph whose base state is not a map")
    try:
        if base is None:
            return FleetGraph.from_journal(entries, config)
        return FleetGraph.from_state(base, entries, config)
    except Exception as exc:  # noqa: BLE001 - any failure: the journal does not fit this code
        what = "journal" if base is None else "state and journal"
        raise NotSnapshotable(
            f"the fleet graph {what} does not replay ({type(exc).__name__}: {exc})"
        ) from None


def _decode_array(obj: dict[str, Any]) -> Any:
    key = "__nd__" if "__nd__" in obj else "__np__"
    dtype = np.dtype(obj[key])
    if dtype.kind not in "biufc":
        raise NotSnapshotable(f"an array of dtype {dtype} in a snapshot")
    arr = np.frombuffer(obj["data"], dtype=dtype).reshape(obj["shape"]).copy()
    return arr if key == "__nd__" else arr[()]


def _decode_map(obj: dict[str, Any]) -> dict[Any, Any]:
    out: dict[Any, Any] = (
        defaultdict(_FACTORIES[obj["default"]])
        if obj["__map__"] == "defaultdict"
        else _MAPS[obj["__map__"]]()
    )
    for k, v in obj["items"]:
        out[_decode(k)] = _decode(v)  # item by item: Counter(pairs) would count the pairs
    return out


# --- classes ---------------------------------------------------------------------------------


def _qualname(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _check_own(cls: type, path: str) -> None:
    if not cls.__module__.startswith(_PACKAGES):
        raise NotSnapshotable(f"{path} is a {_qualname(cls)}, not a type of GPC's own packages")


def _own_class(name: Any) -> Any:
    """A class of GPC's own packages by `module:qualname`; nothing else is ever looked up."""
    if not isinstance(name, str) or ":" not in name:
        raise NotSnapshotable(f"bad class name {name!r} in a snapshot")
    module, qualname = name.split(":", 1)
    if not module.startswith(_PACKAGES):
        raise NotSnapshotable(f"{name} is not a class of GPC's own packages")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        if part.startswith("__"):
            raise NotSnapshotable(f"bad class name {name!r} in a snapshot")
        obj = getattr(obj, part, None)
    return obj
