"""fitbrdf HDF5 files (samples and fit results), the format dispatcher, and atomic writes."""
import math
import os
import time

import h5py
import numpy as np
import pytest

from fitbrdf.errors import FitbrdfError, InputFileError
from fitbrdf.io.samples import _known_sound, freeze, is_frozen
from fitbrdf.io import (
    Samples,
    atomic_output,
    read_result_hdf5,
    read_samples,
    read_samples_hdf5,
    write_result_hdf5,
    write_samples,
    write_samples_hdf5,
)

N = 400


def make_samples(n=N, channels=("R", "G", "B"), seed=0):
    rng = np.random.default_rng(seed)
    wi, wo = rng.normal(size=(2, n, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    value = rng.lognormal(size=(n, len(channels)))
    valid = rng.random(n) < 0.8
    value[~valid] = -1.0
    value[np.flatnonzero(~valid)[0]] = np.nan  # raw garbage where invalid is kept as is
    return Samples(
        wi=wi, wo=wo, value=value, weight=rng.random(n), valid=valid, channels=channels,
        units="1/sr", source="measured/original.binary",
        attrs={"format": "merl", "grid": [90, 90, 180], "note": {"ok": True, "x": 0.1}},
    )


@pytest.fixture
def samples():
    return make_samples()


@pytest.fixture
def good_file(tmp_path, samples):
    path = tmp_path / "samples.h5"
    write_samples_hdf5(path, samples)
    return path


def refused(path, reader=read_samples_hdf5):
    with pytest.raises(InputFileError) as caught:
        reader(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert caught.value.path == str(path)
    return message


# --------------------------------------------------------------------------- samples

def test_samples_round_trip(good_file, samples):
    back = read_samples_hdf5(good_file)
    for name in ("wi", "wo", "value", "weight", "valid"):
        mine, theirs = getattr(samples, name), getattr(back, name)
        assert theirs.dtype == mine.dtype
        np.testing.assert_array_equal(theirs, mine)  # NaN in an invalid row compares equal
    assert back.channels == samples.channels and back.units == samples.units
    assert back.attrs == samples.attrs
    # The returned source names this file, for later messages; the provenance stays inside.
    assert back.source == str(good_file)
    with h5py.File(good_file, "r") as file:
        assert file.attrs["source"] == samples.source


def test_samples_file_follows_the_schema(good_file):
    with h5py.File(good_file, "r") as file:
        assert file.attrs["format"] == "fitbrdf-samples" and file.attrs["version"] == 1
        assert list(file.attrs["channels"]) == ["R", "G", "B"]
        assert file.attrs["units"] == "1/sr"
        for name, shape in [("wi", (N, 3)), ("wo", (N, 3)), ("value", (N, 3)), ("weight", (N,))]:
            dataset = file[name]
            assert dataset.shape == shape and dataset.dtype == np.dtype("<f8")
            assert dataset.compression == "gzip" and dataset.shuffle
        assert file["valid"].dtype == np.uint8
        assert isinstance(file["attrs"].attrs["json"], str)


def test_single_channel_samples_round_trip(tmp_path):
    grey = make_samples(channels=("Y",), seed=4)
    write_samples_hdf5(tmp_path / "grey.h5", grey)
    back = read_samples_hdf5(tmp_path / "grey.h5")
    assert back.channels == ("Y",) and back.value.shape == (N, 1)


def test_samples_writer_is_deterministic(tmp_path, samples):
    first, second = tmp_path / "first.h5", tmp_path / "elsewhere" / "second.h5"
    second.parent.mkdir()
    write_samples_hdf5(first, samples)
    time.sleep(1.1)  # HDF5 timestamps have one-second resolution
    write_samples_hdf5(second, samples)
    assert first.read_bytes() == second.read_bytes()


def test_writer_refuses_samples_the_reader_would_refuse(tmp_path, samples):
    target = tmp_path / "none.h5"
    nothing_valid = samples.select(~samples.valid)
    with pytest.raises(FitbrdfError, match="no valid sample") as caught:
        write_samples_hdf5(target, nothing_valid)
    assert str(caught.value).startswith(f"{target}: samples not written")
    unserialisable = Samples(samples.wi, samples.wo, samples.value, samples.weight, samples.valid,
                             attrs={"handle": object()})
    with pytest.raises(FitbrdfError, match="JSON"):
        write_samples_hdf5(target, unserialisable)
    assert list(tmp_path.iterdir()) == []


def modified(path, change):
    with h5py.File(path, "r+") as file:
        change(file)
    return path


def replace(name, data):
    def change(file):
        del file[name]
        file[name] = data
    return change


def set_attr(name, value):
    def change(file):
        file.attrs[name] = value
    return change


def del_attr(name):
    def change(file):
        del file.attrs[name]
    return change


def poke(name, index, value):
    def change(file):
        data = file[name][()]
        data[index] = value
        del file[name]
        file[name] = data
    return change


def claimed(name, rows, columns=(), dtype="<f8"):
    """Replace `name` by a dataset whose shape claims `rows` rows but whose chunks were never
    written: the file stays a few kilobytes, whatever it claims."""
    def change(file):
        del file[name]
        file.create_dataset(name, shape=(rows,) + columns, dtype=dtype, chunks=(1024,) + columns)
    return change


BAD_SAMPLES = {
    "no format": (del_attr("format"), "no root attribute 'format'"),
    "other format": (set_attr("format", "fitbrdf-result"), "format is 'fitbrdf-result', expected 'fitbrdf-samples'"),
    "future version": (set_attr("version", 2), "unsupported version 2"),
    "text version": (set_attr("version", "1"), "unsupported version '1'"),
    "no version": (del_attr("version"), "missing root attribute 'version'"),
    "no channels": (del_attr("channels"), "missing root attribute 'channels'"),
    "numeric channels": (set_attr("channels", [1, 2, 3]), "'channels' must be a 1-D array of strings"),
    "no units": (del_attr("units"), "missing root attribute 'units'"),
    "no wi": (lambda f: f.__delitem__("wi"), "missing dataset 'wi'"),
    "no wo": (lambda f: f.__delitem__("wo"), "missing dataset 'wo'"),
    "no value": (lambda f: f.__delitem__("value"), "missing dataset 'value'"),
    "no weight": (lambda f: f.__delitem__("weight"), "missing dataset 'weight'"),
    "no valid": (lambda f: f.__delitem__("valid"), "missing dataset 'valid'"),
    "group for weight": (lambda f: (f.__delitem__("weight"), f.create_group("weight")),
                         "'weight' is a group, not a dataset"),
    "wi (N, 2)": (replace("wi", np.zeros((N, 2))), "dataset 'wi' has shape (400, 2), expected (N, 3)"),
    "wi 1-D": (replace("wi", np.zeros(N)), "dataset 'wi' has shape (400,), expected (N, 3)"),
    "short wo": (replace("wo", np.zeros((N - 1, 3))), "dataset 'wo' has shape (399, 3), expected (400, 3)"),
    "value columns": (replace("value", np.zeros((N, 2))), "dataset 'value' has shape (400, 2), expected (400, 3)"),
    "weight 2-D": (replace("weight", np.zeros((N, 1))), "dataset 'weight' has shape (400, 1), expected (400,)"),
    "long valid": (replace("valid", np.ones(N + 1, np.uint8)), "dataset 'valid' has shape (401,), expected (400,)"),
    "text wi": (replace("wi", np.full((N, 3), "x", dtype="S1")), "dataset 'wi' has dtype |S1, expected real numbers"),
    "complex value": (replace("value", np.zeros((N, 3), complex)), "dataset 'value' has dtype complex128"),
    "float valid": (replace("valid", np.ones(N)), "dataset 'valid' has dtype float64, expected uint8 or bool"),
    "valid = 2": (poke("valid", 3, 2), "'valid' holds values other than 0 and 1"),
    "NaN in wi": (poke("wi", (5, 0), np.nan), "wi holds non-finite values"),
    "inf in wo": (poke("wo", (6, 2), np.inf), "wo holds non-finite values"),
    "non-unit wi": (poke("wi", (7, 0), 3.0), "wi are not unit vectors"),
    "inf weight": (poke("weight", 8, np.inf), "weights must be finite and non-negative"),
    "negative weight": (poke("weight", 9, -1.0), "weights must be finite and non-negative"),
    "NaN in valid value": (lambda f: poke("value", (int(np.flatnonzero(f["valid"][()])[0]), 1), np.nan)(f),
                           "1 valid samples hold NaN or inf values"),
    "nothing valid": (replace("valid", np.zeros(N, np.uint8)), "no valid sample"),
    "bad attrs JSON": (lambda f: f["attrs"].attrs.__setitem__("json", "{oops"), "group 'attrs' holds invalid JSON"),
    "attrs not a dict": (lambda f: f["attrs"].attrs.__setitem__("json", "[1]"), "must hold a JSON object"),
    "bool value": (replace("value", np.ones((N, 3), bool)), "dataset 'value' has dtype bool, expected real numbers"),
    "null value": (lambda f: (f.__delitem__("value"), f.create_dataset("value", data=h5py.Empty("<f8"))),
                   "dataset 'value' is empty (a null dataspace"),
    "scalar weight": (replace("weight", 1.0), "dataset 'weight' has shape (), expected (400,)"),
    # Shapes are compared before anything is read: a claim of 2^40 rows costs nothing.
    "huge wi": (claimed("wi", 2**40, (3,)), "dataset 'wo' has shape (400, 3), expected (1099511627776, 3) like 'wi'"),
    "version array": (set_attr("version", np.arange(100)), "unsupported version a int64 array of shape (100,)"),
    "format essay": (set_attr("format", "fitbrdf " * 1000), "format is 'fitbrdf fitbrdf"),
}


@pytest.mark.parametrize("case", BAD_SAMPLES)
def test_bad_samples_files_are_refused(case, good_file):
    change, fragment = BAD_SAMPLES[case]
    message = refused(modified(good_file, change))
    assert fragment in message


def test_non_hdf5_damaged_and_missing_files_are_refused(tmp_path, good_file):
    text = tmp_path / "notes.h5"
    text.write_text("wi,wo,value\n")
    assert refused(text).endswith("not an HDF5 file")
    cut = tmp_path / "cut.h5"
    cut.write_bytes(good_file.read_bytes()[:3000])
    assert "cannot be opened as HDF5" in refused(cut)
    assert refused(tmp_path / "missing.h5").endswith("no such file")
    assert "is a directory" in refused(tmp_path)


def test_claimed_terabytes_are_refused_before_any_allocation(good_file):
    rows = 2**40
    for name, columns, dtype in [("wi", (3,), "<f8"), ("wo", (3,), "<f8"), ("value", (3,), "<f8"),
                                 ("weight", (), "<f8"), ("valid", (), "u1")]:
        modified(good_file, claimed(name, rows, columns, dtype))
    assert good_file.stat().st_size < 100_000
    message = refused(good_file)
    assert "dataset 'wi' of shape (1099511627776, 3) is too large to load (2.46e+04 GiB" in message
    assert "more than this machine's memory" in message


def test_empty_oversized_and_damaged_files(tmp_path, good_file, samples):
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    assert refused(empty).endswith("empty file, not an HDF5 file")

    # HDF5 records where its data ends: trailing bytes are not part of the file's content.
    padded = tmp_path / "padded.h5"
    padded.write_bytes(good_file.read_bytes() + bytes(range(256)) * 4)
    back = read_samples_hdf5(padded)
    np.testing.assert_array_equal(back.value, samples.value)

    # fletcher32 checksums every chunk: a flipped byte in the data is caught on reading.
    with h5py.File(good_file, "r") as file:
        offset = file["value"].id.get_chunk_info(0).byte_offset
    data = bytearray(good_file.read_bytes())
    data[offset + 100] ^= 0xFF
    damaged = tmp_path / "damaged.h5"
    damaged.write_bytes(bytes(data))
    assert "damaged HDF5 data" in refused(damaged)


def test_other_real_dtypes_and_byte_orders_are_read_as_float64(good_file, samples):
    """Big-endian and single-precision datasets hold the same numbers: they are converted,
    not refused (h5py converts byte order on reading)."""
    def change(file):
        for name, dtype in [("wi", ">f8"), ("wo", ">f8"), ("value", ">f4"), ("weight", "<f4")]:
            replace(name, np.asarray(getattr(samples, name)).astype(dtype))(file)
        replace("valid", samples.valid)(file)

    back = read_samples_hdf5(modified(good_file, change))
    for name in ("wi", "wo", "value", "weight"):
        assert getattr(back, name).dtype == np.float64
    np.testing.assert_array_equal(back.wi, samples.wi)
    np.testing.assert_array_equal(back.wo, samples.wo)
    np.testing.assert_allclose(back.value, samples.value, rtol=1e-7)
    np.testing.assert_allclose(back.weight, samples.weight, rtol=1e-7)
    np.testing.assert_array_equal(back.valid, samples.valid)


def test_missing_attrs_group_means_no_metadata(good_file):
    modified(good_file, lambda f: f.__delitem__("attrs"))
    assert read_samples_hdf5(good_file).attrs == {}


# --------------------------------------------------------------------------- dispatch

def test_read_and_write_samples_dispatch(tmp_path, samples):
    for name in ("a.h5", "b.HDF5"):
        write_samples(tmp_path / name, samples)
        assert read_samples(tmp_path / name).n_valid == samples.n_valid
    # Recognised by content whatever the name.
    os.rename(tmp_path / "a.h5", tmp_path / "a.dat")
    assert read_samples(tmp_path / "a.dat").n == samples.n
    with pytest.raises(FitbrdfError, match=r"cannot write samples as '\.csv'; supported: \.h5, \.hdf5"):
        write_samples(tmp_path / "c.csv", samples)
    assert not (tmp_path / "c.csv").exists()


def test_read_samples_refuses_unknown_formats(tmp_path):
    unknown = tmp_path / "table.txt"
    unknown.write_bytes(b"0.1 0.2 0.3\n")
    message = refused(unknown, read_samples)
    assert "unknown format" in message and "MERL .binary" in message and ".h5" in message
    assert refused(tmp_path / "nothing.h5", read_samples).endswith("no such file")
    assert "is a directory" in refused(tmp_path, read_samples)
    misnamed = tmp_path / "text.h5"
    misnamed.write_text("hello")
    assert refused(misnamed, read_samples).endswith("not an HDF5 file")


# --------------------------------------------------------------------------- fit results

def make_result():
    return {
        "model": "ggx+lambert",
        "params": {"kd": [0.1, 0.2, 1 / 3], "alpha": 0.0123456789012345, "ks": [5e-324, 1e300, -0.0],
                   "covariance": [[1.0, 0.5], [0.5, 2.0]], "empty": []},
        "metrics": {"rmse_log": 0.01234, "l2_cos": 1e-17, "worst": 7.0},
        "loss": "log",
        "status": "successful",
        "iterations": 37,
        "time_s": 1.25,
        "converged": True,
        "note": None,
        "huge": 2**70,
        "solver": {"name": "lm", "tolerances": [1e-8, 1e-10], "polish": False},
        "samples": "measured/cardboard.binary",
    }


def test_result_round_trip_is_equal_with_types_kept(tmp_path):
    result = make_result()
    write_result_hdf5(tmp_path / "fit.h5", result)
    back = read_result_hdf5(tmp_path / "fit.h5")
    assert back == result
    assert type(back["params"]["alpha"]) is float and type(back["iterations"]) is int
    assert type(back["params"]["kd"]) is list and type(back["params"]["kd"][0]) is float
    assert back["converged"] is True and back["note"] is None
    assert math.copysign(1.0, back["params"]["ks"][2]) == -1.0


def test_result_nan_and_numpy_values(tmp_path):
    result = make_result()
    result["metrics"]["failed"] = float("nan")
    result["params"]["alpha"] = np.float64(0.5)
    result["iterations"] = np.int64(12)
    write_result_hdf5(tmp_path / "fit.h5", result)
    back = read_result_hdf5(tmp_path / "fit.h5")
    assert math.isnan(back["metrics"]["failed"])
    assert back["params"]["alpha"] == 0.5 and back["iterations"] == 12 and type(back["iterations"]) is int


def test_result_file_schema_and_determinism(tmp_path):
    write_result_hdf5(tmp_path / "one.h5", make_result())
    time.sleep(1.1)
    write_result_hdf5(tmp_path / "two.h5", make_result())
    assert (tmp_path / "one.h5").read_bytes() == (tmp_path / "two.h5").read_bytes()
    with h5py.File(tmp_path / "one.h5", "r") as file:
        assert file.attrs["format"] == "fitbrdf-result" and file.attrs["version"] == 1
        assert file["params/kd"].shape == (3,) and file["params/alpha"].shape == ()
        assert file["metrics"].attrs["worst"] == 7.0
        assert file.attrs["model"] == "ggx+lambert" and file.attrs["iterations"] == 37
        assert sorted(file.attrs["json_keys"]) == ["converged", "huge", "note", "solver"]


@pytest.mark.parametrize("change, fragment", [
    (lambda r: r.pop("model"), "result['model'] must be a str"),
    (lambda r: r.pop("metrics"), "result['metrics'] must be a dict"),
    (lambda r: r.update(version=3), "reserved"),
    (lambda r: r["params"].update(alpha="rough"), "parameter 'alpha' must be a number"),
    (lambda r: r["params"].update(kd=[[1.0], [1.0, 2.0]]), "parameter 'kd'"),
    (lambda r: r["params"].update({"a/b": 1.0}), "parameter name 'a/b'"),
    (lambda r: r["metrics"].update(rmse="low"), "metric 'rmse' must be"),
    (lambda r: r.update(handle=object()), "result['handle']"),
])
def test_result_writer_refuses_bad_dicts_and_writes_nothing(tmp_path, change, fragment):
    result = make_result()
    change(result)
    with pytest.raises(FitbrdfError, match="result not written") as caught:
        write_result_hdf5(tmp_path / "fit.h5", result)
    assert fragment in str(caught.value)
    assert list(tmp_path.iterdir()) == []


def set_result_attr(name, value):
    return lambda f: f.attrs.__setitem__(name, value)


@pytest.mark.parametrize("change, fragment", [
    (set_result_attr("format", "fitbrdf-samples"), "format is 'fitbrdf-samples', expected 'fitbrdf-result'"),
    (set_result_attr("version", 0), "unsupported version 0"),
    (lambda f: f.__delitem__("params"), "missing group 'params'"),
    (lambda f: f.__delitem__("metrics"), "missing group 'metrics'"),
    (lambda f: f.attrs.__delitem__("model"), "missing root attribute 'model'"),
    (set_result_attr("json_keys", np.array(["nowhere"], dtype=h5py.string_dtype())), "absent attributes ['nowhere']"),
    (set_result_attr("solver", "{not json"), "root attribute 'solver' holds invalid JSON"),
    (lambda f: f["metrics"].attrs.__setitem__("rmse_log", "small"), "metric 'rmse_log' is 'small'"),
    (lambda f: (f["params"].__delitem__("kd"), f["params"].__setitem__("kd", np.array([b"x"]))),
     "dataset 'kd' has dtype |S1"),
])
def test_bad_result_files_are_refused(tmp_path, change, fragment):
    path = tmp_path / "fit.h5"
    write_result_hdf5(path, make_result())
    assert fragment in refused(modified(path, change), read_result_hdf5)


def test_result_reader_refuses_a_samples_file(good_file):
    assert "expected 'fitbrdf-result'" in refused(good_file, read_result_hdf5)


# --------------------------------------------------------------------------- atomic output

def test_atomic_output_moves_into_place_with_default_permissions(tmp_path):
    target = tmp_path / "out.bin"
    with atomic_output(target) as temporary:
        assert os.path.dirname(temporary) == str(tmp_path) and not os.path.exists(target)
        with open(temporary, "wb") as out:
            out.write(b"done")
    assert target.read_bytes() == b"done"
    assert os.listdir(tmp_path) == ["out.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_output_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError):
        with atomic_output(target) as temporary:
            with open(temporary, "wb") as out:
                out.write(b"half")
            raise RuntimeError("writer failed")
    assert os.listdir(tmp_path) == []


def test_atomic_output_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_output(target) as temporary:
            with open(temporary, "wb") as out:
                out.write(b"new but unfinished")
            raise KeyboardInterrupt
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["out.bin"]


def test_failing_hdf5_writer_leaves_nothing(tmp_path, samples, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(h5py.Group, "create_group", broken)
    with pytest.raises(OSError, match="disk full"):
        write_samples_hdf5(tmp_path / "out.h5", samples)
    assert os.listdir(tmp_path) == []


def test_check_remembers_only_arrays_that_cannot_change():
    samples = make_samples()
    samples.check()
    samples.wi[7] = (3.0, 0.0, 0.0)  # writeable: checked again, and refused
    with pytest.raises(FitbrdfError, match="wi are not unit vectors"):
        samples.check()
    frozen = make_samples()
    for a in (frozen.wi, frozen.wo, frozen.weight):
        freeze(a)
    frozen.check()
    assert all(_known_sound(a, what) for a, what in ((frozen.wi, "unit"), (frozen.wo, "unit"),
                                                       (frozen.weight, "measure")))
    with pytest.raises(ValueError, match="read-only"):
        frozen.wi[7] = (3.0, 0.0, 0.0)
    # A read-only view of a writeable array can change through it: not remembered.
    owner = np.ones((4, 3))
    view = owner[:]
    view.setflags(write=False)
    assert not is_frozen(view) and is_frozen(freeze(view)) and not owner.flags.writeable
