"""A reconstructor bank: predictive reconstructors over a grid of conditions, built on Dask.

Conditions drift through a night; a controller that keeps a bank of
reconstructors switches to the one of the nearest condition instead of
waiting for a new one.  A bank is a configuration (the system, its priors,
frames and delay) and a grid of conditions: the product of the axes of a
``[grid]`` table, e.g. ::

    [grid]
    r0 = [0.08, 0.12, 0.16, 0.20]        # m, atmosphere.r0 (at atmosphere.wavelength)
    snr = [10.0, 100.0]                  # wfs.snr
    speed_scale = [0.5, 1.0, 2.0]        # multiplies every layer's speed
    direction_offset = [0.0, 90.0]       # degrees added to every layer's direction
    "atmosphere.L0" = [10.0, 25.0]       # any other scalar config key by its dotted name

Each condition is one task: the float32 DM-space reconstructors of the
configuration's priors and their predicted DM-space variance
(:func:`compute_entry`).  The tasks run on dask.distributed
(:func:`build_bank`: a ``LocalCluster`` by default, or an existing
scheduler), or one after another in this process (``workers=0``).

The store, a folder::

    BANK/bank.json          the configuration, the grid, the stgpao version (written first)
    BANK/index.json         the finished entries in grid order: id, file, conditions
    BANK/entries/<id>.h5    one entry: reconstructors, variance maps, its full configuration

Every file is written atomically by the client as its task finishes, so a
crash loses only the tasks in flight, and a rerun with the same
configuration and grid skips the finished entries.  :class:`Bank` reads a
store: ``len``, iteration over the entries, and :meth:`Bank.nearest`.

The package by job: :mod:`stgpao.bank.grid` (the axes, GRID.toml, one
condition's configuration), :mod:`stgpao.bank.store` (the folder, its index,
reading entries), :mod:`stgpao.bank.build` (the tasks, Dask) and
:mod:`stgpao.bank.select` (the axes measured by a telemetry fit).  Every name
is importable from ``stgpao.bank``.
"""

from __future__ import annotations

from .build import BuildReport, build_bank, compute_entry
from .grid import NAMED_AXES, BankGrid, condition_config, entry_id, load_grid, parse_grid
from .select import conditions_from_fit, fit_system_config
from .store import BANK_FILE as BANK_FILE, ENTRIES_DIR as ENTRIES_DIR, INDEX_FILE as INDEX_FILE, Bank, BankEntry

__all__ = [
    "NAMED_AXES",
    "BankGrid",
    "BankEntry",
    "Bank",
    "BuildReport",
    "parse_grid",
    "load_grid",
    "condition_config",
    "entry_id",
    "compute_entry",
    "build_bank",
    "conditions_from_fit",
    "fit_system_config",
]
