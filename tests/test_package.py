import dail_jax


def test_version_is_semver():
    parts = dail_jax.__version__.split(".")
    assert len(parts) == 3 and all(p.isdigit() for p in parts)
