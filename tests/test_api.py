"""The package's public names are the real functions (signatures in help and editors), imported
on first use so that ``import minkunext`` stays cheap."""
import importlib
import inspect
import subprocess
import sys

import pytest

import minkunext
import minkunext.evaluation


@pytest.mark.parametrize("package", [minkunext, minkunext.evaluation])
def test_public_names_are_the_real_functions(package):
    for name in package.__all__:
        if name == "__version__":
            continue
        value = getattr(package, name)
        home = importlib.import_module(value.__module__)
        assert getattr(home, name) is value, name  # not a wrapper defined in __init__
        assert "args" not in inspect.signature(value).parameters, name
        assert name in dir(package)


def test_signatures_show():
    from minkunext.embedding import embed_clouds
    assert minkunext.embed_clouds is embed_clouds
    assert list(inspect.signature(minkunext.embed_clouds).parameters)[:2] == ["model", "clouds"]
    assert "areas" in inspect.signature(minkunext.evaluation.evaluate).parameters
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        minkunext.nope


def test_import_is_cheap():
    code = "import sys, minkunext, minkunext.evaluation; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
