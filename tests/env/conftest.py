import pytest


@pytest.fixture(scope="session")
def tasks():
    """Two generated tasks of the embedded default config (generated once per test session)."""
    from gizmo_gym.tasks import default_config, generate_task

    cfg = default_config()
    return [generate_task(cfg, 0), generate_task(cfg, 7)]  # an asymmetric and a symmetric object
