"""fitbrdf.allocator: the CLI's glibc thresholds, set where glibc is, never where the user said no."""
import platform

from fitbrdf import allocator


def test_thresholds_set_on_glibc_and_not_when_opted_out_or_elsewhere():
    assert allocator.keep_freed_memory({}) is (platform.libc_ver()[0] == "glibc")
    assert allocator.keep_freed_memory({"FITBRDF_MALLOC": "0"}) is False
    assert allocator.keep_freed_memory({}, libc_name="libno-such-libc.so") is False
