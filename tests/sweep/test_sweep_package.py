"""The cosim.sweep package: its public names, and an import that loads nothing heavy."""

from __future__ import annotations

import subprocess
import sys

import pytest

import cosim.sweep


def test_every_public_name_comes_from_its_module():
    for name in cosim.sweep.__all__:
        value = getattr(cosim.sweep, name)
        home = sys.modules[f"cosim.sweep.{cosim.sweep._HOME[name]}"]
        assert getattr(home, name) is value
    assert sorted(cosim.sweep._HOME) == sorted(cosim.sweep.__all__)
    assert "fly" in dir(cosim.sweep)


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_name"):
        cosim.sweep.no_such_name  # noqa: B018


def test_import_loads_no_validator_table_or_cluster_library():
    code = ("import sys, cosim.sweep; "
            "print(sorted(m for m in ('pydantic', 'pyarrow', 'dask', 'numpy') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    assert out.strip() == "[]"
