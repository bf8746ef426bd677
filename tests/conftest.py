"""Shared test setup: CPU only, float32 matmuls, and one persistent compilation cache for the run."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# MuJoCo picks its GL backend when first imported, and modules collected before test_render import it
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import jax  # noqa: E402
import pytest  # noqa: E402

from cronus_jax.cli import enable_compilation_cache  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
enable_compilation_cache(min_compile_time_s=0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(items):
    """Tests marked `slow` (over 100 s in CI) run first, so that neither xdist worker ends the run alone on one of
    them while the other idles; `--dist worksteal` then moves the fast tests to whichever worker is free."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: the rest keep their order


@pytest.fixture(scope="session")
def tiny_config():
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset

    return CronusConfig.from_dict(model_preset("tiny"))


@pytest.fixture(scope="session")
def tiny_workdir(tmp_path_factory):
    """A one-step tiny training run (shared by the policy, server and evaluation tests)."""
    from test_train import _config

    from cronus_jax.train.loop import train

    workdir = tmp_path_factory.mktemp("run")
    train(_config(steps=1), workdir, progress=False)
    return workdir


@pytest.fixture(scope="session")
def bundle(tiny_workdir, tmp_path_factory):
    from cronus_jax.train.export import export

    return export(tiny_workdir, tmp_path_factory.mktemp("bundles") / "tiny")
