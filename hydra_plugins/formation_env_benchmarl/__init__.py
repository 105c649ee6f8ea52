"""Hydra search-path plugin: ``python -m benchmarl.run task=formation/<name> ...`` finds formation_env's tasks.

Hydra imports every module of the ``hydra_plugins`` namespace package (no ``hydra_plugins/__init__.py``, so
several distributions can ship plugins into it) and calls each ``SearchPathPlugin`` before it composes a
config. This one adds ``pkg://formation_env.benchmarl.conf`` (``task/formation/*.yaml``) and imports
:mod:`formation_env.benchmarl`, which registers the tasks in BenchMARL's registry, only when BenchMARL is the
running application (``benchmarl`` imported): any other Hydra app keeps its own search path and never imports
torch through this plugin.
"""

from __future__ import annotations

import sys

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

#: The config folder this plugin adds.
SEARCH_PATH = "pkg://formation_env.benchmarl.conf"


class FormationEnvSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if "benchmarl" not in sys.modules:
            return
        import formation_env.benchmarl  # noqa: F401  (registers formation/<task> with BenchMARL)

        search_path.append(provider="formation-env", path=SEARCH_PATH)
