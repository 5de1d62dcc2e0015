"""The link package's shape: cheap event imports, lazy public names, doctests found once."""

from __future__ import annotations

import doctest
import importlib
import subprocess
import sys

import pytest

import mavroute.link as link


def test_importing_the_events_does_not_import_pymavlink_or_the_dialect():
    probe = "import mavroute.link.events, sys; print('pymavlink' in sys.modules or 'mavroute.link.dialect' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_public_names_load_on_first_use():
    from mavroute.link import Codec, TlogWriter, load_signing_key
    from mavroute.link.codec import Codec as codec_class
    from mavroute.link.tlog import TlogWriter as writer_class

    assert Codec is codec_class and TlogWriter is writer_class and callable(load_signing_key)
    assert set(link.__all__) <= set(dir(link))
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        link.Nope  # noqa: B018


@pytest.mark.parametrize("name", ["codec", "_framing", "_signing", "tlog", "transport"])
def test_each_module_has_doctest_examples(name):
    # pytest's --doctest-modules (pyproject addopts, testpaths "mavroute") runs them, once;
    # this only checks that they exist.
    module = importlib.import_module(f"mavroute.link.{name}")
    examples = sum(len(test.examples) for test in doctest.DocTestFinder().find(module))
    assert examples > 0
