"""Names of a package loaded on first use (PEP 562), so that importing the package costs nothing."""
from __future__ import annotations

import importlib


def lazy_names(package: str, table: dict[str, str]):
    """(`__getattr__`, `__dir__`) for `package`, whose public name → defining module is `table`:
    a name is imported from its module when first asked for, then kept in the package's namespace."""
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str):
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(table))

    return __getattr__, __dir__
