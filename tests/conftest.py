"""Test set-up: one torch thread (2-core CI machines run far faster that way), headless matplotlib, and the
longest modules first.

Order: the modules with the most `slow`-marked tests run first (stable: the modules' tests stay together and
in file order, so a module's fixtures are built once per worker, and modules without a slow test keep their
order). xdist hands tests out in that order (`--dist loadgroup`, pyproject.toml), so the minutes-long flights
and compiles start while the other worker still has short tests to take, instead of one of them starting last
and leaving a core idle at the end.
"""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    slow: dict[str, int] = {}
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        slow[module] = slow.get(module, 0) + (item.get_closest_marker("slow") is not None)
    items.sort(key=lambda item: -slow[item.nodeid.split("::", 1)[0]])
