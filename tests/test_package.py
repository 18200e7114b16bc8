"""The package's public namespace: every name of `__all__` resolves to its module's object,
and importing the package (or the command line, for --help) loads no JAX."""

import subprocess
import sys

import hosmjax as hj


def test_every_public_name_resolves_to_its_module():
    from hosmjax import _MODULE_OF

    assert set(hj.__all__) == set(_MODULE_OF)
    for name in hj.__all__:
        obj = getattr(hj, name)
        module = sys.modules["hosmjax" + _MODULE_OF[name]]
        assert obj is getattr(module, name), name
    assert set(hj.__all__) <= set(dir(hj))


def test_import_and_help_load_no_jax():
    probe = (
        "import sys\n"
        "import hosmjax, hosmjax._cli\n"
        "assert 'jax' not in sys.modules, 'importing hosmjax loaded JAX'\n"
        "try:\n"
        "    hosmjax._cli.main(['--help'])\n"
        "except SystemExit as exc:\n"
        "    assert exc.code == 0\n"
        "assert 'jax' not in sys.modules, '--help loaded JAX'\n"
        "hosmjax.paper_loop\n"
        "assert 'jax' in sys.modules\n"
    )
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "usage: hosmjax" in p.stdout


def test_importing_every_module_creates_no_array():
    """Loading every public name creates no JAX array (a default made at import, before the
    caller switches on float64, would be float32 for good): the defaults are built when a
    class is instantiated, so a case built after `jax_enable_x64` is float64 throughout."""
    probe = (
        "import warnings\n"
        "warnings.simplefilter('error')\n"
        "import hosmjax as hj\n"
        "for name in hj.__all__:\n"
        "    getattr(hj, name)\n"
        "import jax\n"
        "jax.config.update('jax_enable_x64', True)\n"
        "case, loop = hj.Case(), hj.ClosedLoop()\n"
        "leaves = jax.tree_util.tree_leaves((case, loop))\n"
        "bad = [str(a.dtype) for a in leaves if a.dtype.kind == 'f' and a.dtype.itemsize != 8]\n"
        "assert not bad, bad\n"
        "assert case.plant.params.m.dtype == 'float64' and loop.nominal.m.dtype == 'float64'\n"
    )
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
