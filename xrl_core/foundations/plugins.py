"""Plugins: a user's own metrics, Q-estimators and env specs, with no change to xrl.

A plugin is a Python module that, when imported, registers what it adds through the public
registration calls: :func:`xrl_core.envs.spec.register_env`, :func:`xrl_core.metrics.radical.register_radical`
and :func:`xrl_core.metrics.q_estimators.register_q_estimator`. Every front-end reads the registries
(the CLI's choices and help, the dashboard's widgets), so what a plugin registers shows up there.

The front-ends load plugins once, before they build their options, from

- ``XRL_PLUGINS``: module names separated by commas (``XRL_PLUGINS=mypkg.xrl_plugin``), and
- the installed entry points of the group ``xrl.plugins`` (in the plugin package's pyproject:
  ``[project.entry-points."xrl.plugins"] mine = "mypkg.xrl_plugin"``).

A plugin is code the user chose to run: naming it in ``XRL_PLUGINS`` or installing a package that
declares the entry point is the opt-in. Library users import their plugin module themselves.

The processes xrl starts import the same plugins: :func:`load_plugins` leaves every plugin it loaded
(the entry points' too) in ``XRL_PLUGINS``, and a lean process (the walkers that fork env copies)
imports just those with :func:`load_listed_plugins`, without a look at the installed entry points.
docs/EXTENDING.md walks through both newcomer tasks (a metric, an env).
"""

from __future__ import annotations

import importlib
import os
from importlib.metadata import entry_points

from xrl_core.foundations.errors import XRLError

ENV_VAR = "XRL_PLUGINS"
ENTRY_POINT_GROUP = "xrl.plugins"

_loaded: list[str] = []


class PluginError(XRLError):
    """A plugin module that cannot be imported, or that registers something twice."""


def _listed() -> list[str]:
    return [n.strip() for n in os.environ.get(ENV_VAR, "").split(",") if n.strip()]


def plugin_names() -> list[str]:
    """The plugin modules to load: ``XRL_PLUGINS`` first, then the entry points, without repeats."""
    names = _listed()
    try:
        names += [ep.value.split(":")[0] for ep in entry_points(group=ENTRY_POINT_GROUP)]
    except Exception:  # pragma: no cover - a broken distribution's metadata
        pass
    return list(dict.fromkeys(names))


def load_plugins() -> list[str]:
    """Import every plugin module once; returns the modules loaded so far. A failure is one clear line.

    Every plugin loaded is left in ``XRL_PLUGINS``, so the processes xrl starts import it too (a plugin
    may register the env they step)."""
    _import(plugin_names())
    listed = _listed()
    if set(_loaded) - set(listed):
        os.environ[ENV_VAR] = ",".join(dict.fromkeys(listed + _loaded))
    return list(_loaded)


def load_listed_plugins() -> list[str]:
    """Import the plugins named in ``XRL_PLUGINS`` only: for a process xrl started, whose parent has
    put every plugin it loaded there (:func:`load_plugins`)."""
    return _import(_listed())


def _import(names: list[str]) -> list[str]:
    for name in names:
        if name in _loaded:
            continue
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            raise PluginError(f"plugin {name!r} (from {ENV_VAR} or the {ENTRY_POINT_GROUP!r} entry points) cannot"
                              f" be imported: {exc}; install it or put its folder on PYTHONPATH") from None
        except ValueError as exc:  # a registry refusing a second registration of a name
            raise PluginError(f"plugin {name!r}: {exc}; give what it registers a name of its own") from None
        except (Exception, SystemExit, KeyboardInterrupt) as exc:  # noqa: BLE001 - whatever the user's module raises
            # is one line; a plugin that calls sys.exit() or raises KeyboardInterrupt at import must not end the
            # process silently (exit 0) or with a traceback, as --env-module does not.
            what = " ".join(str(exc).split())[:200]
            raise PluginError(f"plugin {name!r} failed while it was imported ({type(exc).__name__}"
                              f"{': ' + what if what else ''}); fix the module, or drop it from {ENV_VAR}") from None
        _loaded.append(name)
    return list(_loaded)
