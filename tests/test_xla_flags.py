"""fitbrdf.xla_flags: the CPU flags are added once, only for the jaxlib versions they were
measured with (an unknown flag aborts XLA), and never where the user said no."""
from fitbrdf import xla_flags

FLAGS = ["--xla_cpu_experimental_ynn_fusion_type=-reduce", "--xla_cpu_use_fusion_emitters=false"]


def test_added_once_after_the_users_flags(monkeypatch):
    monkeypatch.setattr(xla_flags, "_jaxlib_version", lambda: (0, 10))
    environ = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert xla_flags.add_cpu_flags(environ) == FLAGS
    assert environ["XLA_FLAGS"] == " ".join(["--xla_force_host_platform_device_count=2"] + FLAGS)
    assert xla_flags.add_cpu_flags(environ) == []
    assert environ["XLA_FLAGS"].count("ynn_fusion_type") == environ["XLA_FLAGS"].count("fusion_emitters") == 1


def test_a_users_own_setting_of_a_flag_is_kept(monkeypatch):
    monkeypatch.setattr(xla_flags, "_jaxlib_version", lambda: (0, 10))
    environ = {"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=reduce"}
    assert xla_flags.add_cpu_flags(environ) == FLAGS[1:]
    assert environ["XLA_FLAGS"] == f"--xla_cpu_experimental_ynn_fusion_type=reduce {FLAGS[1]}"


def test_untested_jaxlib_or_opting_out_leaves_xla_flags_alone(monkeypatch):
    for version in [(0, 9), (0, 11), (1, 0), None]:
        monkeypatch.setattr(xla_flags, "_jaxlib_version", lambda version=version: version)
        environ = {}
        assert xla_flags.add_cpu_flags(environ) == [] and environ == {}
    monkeypatch.setattr(xla_flags, "_jaxlib_version", lambda: (0, 10))
    environ = {"FITBRDF_XLA_FLAGS": "0"}
    assert xla_flags.add_cpu_flags(environ) == [] and "XLA_FLAGS" not in environ


def test_this_jaxlib_version_is_read():
    version = xla_flags._jaxlib_version()
    assert version is not None and len(version) == 2 and all(isinstance(v, int) for v in version)
