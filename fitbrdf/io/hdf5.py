"""fitbrdf's own HDF5 files: Samples, and fit results.  Schemas in docs/formats.md.

Both files carry root attributes `format` and `version`; readers refuse what they do not
know rather than guess.  Writers are atomic and deterministic (no timestamps, sorted
names), so the same content always gives the same bytes and files can be compared or
hashed.

h5py is imported where it is used: a fit of a MERL file that writes JSON needs none of it, and
its import took 0.08-0.11 s of every `fitbrdf` process (2-core CPU).
"""
from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from ..errors import FitbrdfError, InputFileError
from .atomic import atomic_output
from .paths import check_input_file
from .samples import Samples, freeze

SAMPLES_FORMAT = "fitbrdf-samples"
SAMPLES_VERSION = 1
RESULT_FORMAT = "fitbrdf-result"
RESULT_VERSION = 1
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"

# Keys of a result dict that are not stored as root attributes of their own name.
_RESULT_RESERVED = ("format", "version", "json_keys")
_RESULT_GROUPS = ("params", "metrics")
# Compressed datasets; track_times=False keeps timestamps out so that equal content
# gives equal bytes, and fletcher32 lets a reader notice a damaged chunk.
_COMPRESSED = dict(compression="gzip", shuffle=True, fletcher32=True, track_times=False)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _to_json(value) -> str:
    return json.dumps(value, sort_keys=True, default=_json_default)


def _shown(value) -> str:
    """An attribute value as a one-line message shows it: 2, not numpy 2's np.int64(2).

    Arrays are described rather than printed (numpy's repr spans lines), and long text is
    cut, so that a file cannot make an error message of any size.
    """
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {value.shape}"
    text = repr(value.item() if isinstance(value, np.generic) else value)
    return text if len(text) <= 80 else f"{text[:77]}..."


# --------------------------------------------------------------------------- reading helpers

def _open(path) -> h5py.File:
    import h5py
    if check_input_file(path, "an HDF5 file") == 0:
        raise InputFileError(path, "empty file, not an HDF5 file")
    try:
        if not h5py.is_hdf5(path):
            raise InputFileError(path, "not an HDF5 file")
        return h5py.File(path, "r")
    except OSError as error:
        raise InputFileError(path, f"cannot be opened as HDF5 ({error})") from None


def _text(value):
    """A string attribute's value as str, or None if it is not a string."""
    if isinstance(value, (bytes, np.bytes_)):
        try:
            return bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            return None
    return value if isinstance(value, str) else None


def _string_attr(path, node, name, label=None):
    label = label or f"root attribute '{name}'"
    if name not in node.attrs:
        raise InputFileError(path, f"missing {label}")
    text = _text(node.attrs[name])
    if text is None:
        raise InputFileError(path, f"{label} must be a string, got {_shown(node.attrs[name])}")
    return text


def _check_format(path, file, expected_format, supported_version):
    if "format" not in file.attrs:
        raise InputFileError(path, f"not a {expected_format} file: no root attribute 'format'")
    found = _text(file.attrs["format"])
    if found != expected_format:
        raise InputFileError(path, f"format is {_shown(file.attrs['format'])}, expected '{expected_format}'")
    if "version" not in file.attrs:
        raise InputFileError(path, "missing root attribute 'version'")
    version = file.attrs["version"]
    if not (isinstance(version, (int, np.integer)) and int(version) == supported_version):
        raise InputFileError(
            path, f"unsupported version {_shown(version)} (this fitbrdf reads version {supported_version})"
        )


def _dataset_node(path, node, name, kinds, expected) -> h5py.Dataset:
    """The dataset `name` of `node`, if its dtype kind is one of `kinds`; nothing is read yet."""
    import h5py
    item = node.get(name)
    if item is None:
        raise InputFileError(path, f"missing dataset '{name}'")
    if not isinstance(item, h5py.Dataset):
        raise InputFileError(path, f"'{name}' is a group, not a dataset")
    if item.dtype.kind not in kinds:
        raise InputFileError(path, f"dataset '{name}' has dtype {item.dtype}, expected {expected}")
    if item.shape is None:
        raise InputFileError(path, f"dataset '{name}' is empty (a null dataspace, no values)")
    return item


def _memory_bytes() -> float:
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows) or no such name
        return float("inf")


def _load(path, item: h5py.Dataset, dtype=None):
    """The dataset's values, once its size (a claim of the file's metadata: chunks never
    written cost nothing on disk) is known to fit in memory.  Asking numpy for more than that
    either fails (MemoryError, or ValueError beyond the address space) or, where memory is
    overcommitted, succeeds and has the process killed as the chunks are filled in."""
    name = item.name.lstrip("/")
    size = float(np.prod(item.shape, dtype=float)) * np.dtype(dtype or item.dtype).itemsize
    too_large = f"dataset '{name}' of shape {item.shape} is too large to load ({size / 2**30:.3g} GiB"
    if size > _memory_bytes():
        raise InputFileError(path, f"{too_large}, more than this machine's memory)")
    try:
        return np.asarray(item[()], dtype=dtype)
    except MemoryError:
        raise InputFileError(path, f"{too_large})") from None


def _real(path, node, name):
    return _load(path, _dataset_node(path, node, name, "iuf", "real numbers"), np.float64)


def _check_shape(path, name, shape, expected, described):
    if shape != expected:
        raise InputFileError(path, f"dataset '{name}' has shape {shape}, expected {described}")


# --------------------------------------------------------------------------- samples

def write_samples_hdf5(path, samples: Samples) -> None:
    """Write Samples to a fitbrdf-samples HDF5 file (schema version 1), atomically.

    Samples that read_samples_hdf5 would refuse (non-unit directions, non-finite data,
    no valid sample) are refused here, before anything is written.
    """
    import h5py
    try:
        samples.check()
        attrs_json = _to_json(samples.attrs)
    except (FitbrdfError, TypeError) as error:
        raise FitbrdfError(f"{os.fspath(path)}: samples not written: {error}") from None
    with atomic_output(path) as temporary, h5py.File(temporary, "w") as file:
        file.attrs["format"] = SAMPLES_FORMAT
        file.attrs["version"] = np.int64(SAMPLES_VERSION)
        file.attrs["units"] = samples.units
        file.attrs["channels"] = np.array(samples.channels, dtype=h5py.string_dtype())
        file.attrs["source"] = samples.source
        for name in ("wi", "wo", "value", "weight"):
            file.create_dataset(name, data=np.asarray(getattr(samples, name), dtype="<f8"), **_COMPRESSED)
        file.create_dataset("valid", data=np.asarray(samples.valid, dtype=np.uint8), **_COMPRESSED)
        file.create_group("attrs").attrs["json"] = attrs_json


def read_samples_hdf5(path) -> Samples:
    """Read and check a fitbrdf-samples HDF5 file; InputFileError naming it if unsound.

    The returned Samples' `source` is this file's path, so that later messages name it;
    the `source` recorded inside the file (where the samples came from before) is part
    of the file for provenance only.
    """
    file = _open(path)
    try:
        with file:
            _check_format(path, file, SAMPLES_FORMAT, SAMPLES_VERSION)
            units = _string_attr(path, file, "units")
            channels = _channels(path, file)
            nodes = {name: _dataset_node(path, file, name, "iuf", "real numbers")
                     for name in ("wi", "wo", "value", "weight")}
            nodes["valid"] = _dataset_node(path, file, "valid", "biu", "uint8 or bool")
            # Shapes first, from the file's metadata: a mismatch is refused before any
            # dataset is read, however large the file claims them to be.
            _check_sample_shapes(path, {name: item.shape for name, item in nodes.items()}, channels)
            wi, wo, value, weight = (_load(path, nodes[name], np.float64) for name in ("wi", "wo", "value", "weight"))
            valid = _load(path, nodes["valid"])
            attrs = _json_attrs(path, file)
    except OSError as error:
        raise InputFileError(path, f"damaged HDF5 data ({error})") from None
    if not np.all((valid == 0) | (valid == 1)):
        raise InputFileError(path, "dataset 'valid' holds values other than 0 and 1")
    # Read-only, as a MERL file's grid: the check below is then remembered (Samples.check),
    # and a fit of these samples does not repeat it.
    samples = Samples(
        wi=freeze(wi), wo=freeze(wo), value=value, weight=freeze(weight), valid=valid.astype(bool),
        channels=channels, units=units, source=os.fspath(path), attrs=attrs,
    )
    try:
        samples.check()
    except FitbrdfError as error:
        # check() already starts its message with samples.source, this path.
        raise InputFileError(path, str(error).removeprefix(f"{samples.source}: ")) from None
    return samples


def _check_sample_shapes(path, shapes, channels):
    wi = shapes["wi"]
    if len(wi) != 2 or wi[1] != 3:
        raise InputFileError(path, f"dataset 'wi' has shape {wi}, expected (N, 3)")
    n = wi[0]
    _check_shape(path, "wo", shapes["wo"], (n, 3), f"({n}, 3) like 'wi'")
    _check_shape(path, "value", shapes["value"], (n, len(channels)), f"({n}, {len(channels)}) for channels {channels}")
    _check_shape(path, "weight", shapes["weight"], (n,), f"({n},)")
    _check_shape(path, "valid", shapes["valid"], (n,), f"({n},)")


def _channels(path, file):
    if "channels" not in file.attrs:
        raise InputFileError(path, "missing root attribute 'channels'")
    raw = np.asarray(file.attrs["channels"])
    names = [_text(c) for c in raw.reshape(-1)] if raw.ndim == 1 else [None]
    if not names or None in names:
        raise InputFileError(
            path, f"root attribute 'channels' must be a 1-D array of strings, got {raw.dtype} {raw.shape}"
        )
    return tuple(names)


def _json_attrs(path, file):
    """The `attrs` group's JSON metadata; a file without the group has none."""
    if "attrs" not in file:
        return {}
    text = _string_attr(path, file["attrs"], "json", label="attribute 'json' of group 'attrs'")
    try:
        attrs = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputFileError(path, f"group 'attrs' holds invalid JSON ({error})") from None
    if not isinstance(attrs, dict):
        raise InputFileError(path, f"group 'attrs' must hold a JSON object, got {type(attrs).__name__}")
    return attrs


# --------------------------------------------------------------------------- fit results

def write_result_hdf5(path, result: dict) -> None:
    """Write a fit result dict to a fitbrdf-result HDF5 file (schema version 1), atomically.

    result["model"] is a str, result["params"] maps names to numbers or (nested) lists of
    numbers (stored as float64 datasets), result["metrics"] maps names to numbers (float64
    attributes).  Every other key becomes a root attribute: str, int and float natively,
    anything else JSON-encoded and listed in the root attribute `json_keys`.
    """
    import h5py
    params, metrics, others = _split_result(path, result)
    with atomic_output(path) as temporary, h5py.File(temporary, "w") as file:
        file.attrs["format"] = RESULT_FORMAT
        file.attrs["version"] = np.int64(RESULT_VERSION)
        json_keys = []
        for key in sorted(others):
            stored, is_json = others[key]
            file.attrs[key] = stored
            if is_json:
                json_keys.append(key)
        file.attrs["json_keys"] = np.array(json_keys, dtype=h5py.string_dtype())
        group = file.create_group("params")
        for name in sorted(params):
            group.create_dataset(name, data=params[name], track_times=False)
        group = file.create_group("metrics")
        for name in sorted(metrics):
            group.attrs[name] = metrics[name]


def _split_result(path, result):
    """Validate a result dict before anything is written, and encode each part."""
    def refuse(problem):
        raise FitbrdfError(f"{os.fspath(path)}: result not written: {problem}")

    if not isinstance(result, dict):
        refuse(f"a result must be a dict, got {type(result).__name__}")
    if not isinstance(result.get("model"), str):
        refuse("result['model'] must be a str naming the model")
    for key in _RESULT_GROUPS:
        if not isinstance(result.get(key), dict):
            refuse(f"result['{key}'] must be a dict")
    reserved = [key for key in _RESULT_RESERVED if key in result]
    if reserved:
        refuse(f"keys {reserved} are reserved by the file format")
    params = {}
    for name, value in result["params"].items():
        if not isinstance(name, str) or not name or "/" in name or name == ".":
            refuse(f"parameter name {name!r} must be a non-empty str without '/'")
        try:
            params[name] = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            refuse(f"parameter {name!r} must be a number or a rectangular list of numbers, got {value!r}")
    metrics = {}
    for name, value in result["metrics"].items():
        if not isinstance(name, str) or not name or not _is_real(value):
            refuse(f"metric {name!r} must be a str name with a real number, got {value!r}")
        metrics[name] = np.float64(value)
    others = {}
    for key, value in result.items():
        if key in _RESULT_GROUPS:
            continue
        if not isinstance(key, str) or not key:
            refuse(f"key {key!r} must be a non-empty str")
        try:
            others[key] = _encode_attr(value)
        except TypeError as error:
            refuse(f"result[{key!r}]: {error}")
    return params, metrics, others


def _is_real(value):
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _encode_attr(value):
    """(attribute value, is_json): str, int64-sized int and float natively, the rest as JSON.

    bool goes to JSON because HDF5 has no boolean and would hand back an integer-like enum.
    """
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, str):
        return value, False
    if isinstance(value, float):
        return np.float64(value), False
    if isinstance(value, int) and not isinstance(value, bool) and -(2**63) <= value < 2**63:
        return np.int64(value), False
    return _to_json(value), True


def read_result_hdf5(path) -> dict:
    """Read a fitbrdf-result HDF5 file back into the dict that was written."""
    import h5py
    file = _open(path)
    try:
        with file:
            _check_format(path, file, RESULT_FORMAT, RESULT_VERSION)
            result = _result_attrs(path, file)
            for name in _RESULT_GROUPS:
                if not isinstance(file.get(name), h5py.Group):
                    raise InputFileError(path, f"missing group '{name}'")
            result["params"] = {
                name: _param_value(_real(path, file["params"], name))
                for name in file["params"]
            }
            result["metrics"] = {
                name: _metric_value(path, name, value) for name, value in file["metrics"].attrs.items()
            }
    except OSError as error:
        raise InputFileError(path, f"damaged HDF5 data ({error})") from None
    if not isinstance(result.get("model"), str):
        raise InputFileError(path, "missing root attribute 'model' (a string)")
    return result


def _param_value(array):
    return float(array) if array.ndim == 0 else array.tolist()


def _metric_value(path, name, value):
    if not _is_real(value):
        raise InputFileError(path, f"metric '{name}' is {_shown(value)}, not a real number")
    return float(value)


def _result_attrs(path, file) -> dict[str, Any]:
    raw_keys = np.asarray(file.attrs.get("json_keys", np.array([], dtype=object)))
    json_keys = {_text(k) for k in raw_keys.reshape(-1)}
    if raw_keys.ndim != 1 or None in json_keys:
        raise InputFileError(
            path, f"root attribute 'json_keys' must be a 1-D array of strings, got {raw_keys.dtype} {raw_keys.shape}"
        )
    missing = json_keys - set(file.attrs)
    if missing:
        raise InputFileError(path, f"root attribute 'json_keys' names absent attributes {sorted(missing)}")
    result = {}
    for key, value in file.attrs.items():
        if key in _RESULT_RESERVED:
            continue
        if key in json_keys:
            try:
                result[key] = json.loads(_text(value) or "")
            except json.JSONDecodeError as error:
                raise InputFileError(path, f"root attribute '{key}' holds invalid JSON ({error})") from None
        elif _text(value) is not None:
            result[key] = _text(value)
        elif isinstance(value, (np.integer, np.floating)) and not isinstance(value, np.bool_):
            result[key] = value.item()
        else:
            raise InputFileError(path, f"root attribute '{key}' is {_shown(value)}, not a string or a number")
    return result

