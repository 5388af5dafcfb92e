"""Env factories for the rollout-worker tests (importable in spawned workers: the tests put this directory on
``sys.path``, which spawn passes on).

- ``CountingEnvFactory(cfg, log)``: ``make_env(cfg)``; in a worker process it first makes every
  ``ObservationRenderer`` built there append the worker's pid to ``log`` (``count_renderers``; the training
  process counts with the same function, undone by the test);
- ``failing_env``: raises a ``TaskError`` (an env that cannot be built);
- ``dying_env``: ends its process at once (a worker killed mid-call).
"""

from __future__ import annotations

import os

import gizmo_gym.render as render
from gizmo_gym.env_config import make_env
from gizmo_gym.errors import TaskError


def count_renderers(log: str):
    """From now on, every ``ObservationRenderer`` built in this process appends this pid to ``log``. Returns the
    function that undoes it."""
    base = render.ObservationRenderer

    class Counting(base):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            with open(log, "a") as f:
                f.write(f"{os.getpid()}\n")

    render.ObservationRenderer = Counting  # the env imports it from gizmo_gym.render when it builds one
    return lambda: setattr(render, "ObservationRenderer", base)


class CountingEnvFactory:
    def __init__(self, cfg, log: str):
        self.cfg, self.log, self.parent = cfg, log, os.getpid()
        self.counting = False

    def __call__(self):
        if os.getpid() != self.parent and not self.counting:
            count_renderers(self.log)
            self.counting = True
        return make_env(self.cfg)


def failing_env():
    raise TaskError("task source 'nowhere': no such directory")


def dying_env():
    os._exit(3)
