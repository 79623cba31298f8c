"""Fixtures: the real data the repository ships (``data/``, or another root in ``$POSENOISE_DATA``) and
the noise tables shipped as package data (``posenoise/noise/data/``).

Golden outputs (``tests/expected/``, the :func:`expected` fixture; torchvision's ``assertExpected``
habit): a test computes a dict of named values and calls ``expected("name.npz" or "name.json", values,
rtol=..., atol=...)``; the values are compared with the checked-in file (same keys, dtypes and shapes;
exactly, or within the tolerance the test states and explains). Regeneration never passes:

- a missing file is written from the current output and the test FAILS (so CI can never pass on a
  golden file that nobody checked in); rerun it, review the new file and commit it;
- ``pytest --regen-expected`` rewrites every golden file the selected tests use (a file whose content
  is unchanged keeps its bytes) and each such test is SKIPPED with the reason "regenerated ...": a
  skip, never a pass, and listed in the ``-ra`` summary. Use it after an intended change of
  behaviour, then review ``git diff tests/expected`` and rerun without the flag.

Each test calls ``expected`` once (a regeneration ends the test there).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("POSENOISE_DATA", REPO / "data"))
NOISE_DATA = REPO / "posenoise" / "noise" / "data"

settings.register_profile("default", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("default")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The real data root (``tum/``, ``trajectories/``); its absence is a failure, not a skip."""
    if not (DATA / "trajectories").is_dir():
        pytest.fail(f"the real data was not found at {DATA} (set POSENOISE_DATA to a folder holding trajectories/ "
                    f"and tum/)")
    return DATA


@pytest.fixture(scope="session")
def noise_data_dir() -> Path:
    """The noise tables shipped with the package (PyRobot actuation, Redwood depth)."""
    return NOISE_DATA


@pytest.fixture(scope="session")
def traj_dir(data_dir: Path) -> Path:
    return data_dir / "trajectories"


# ---- golden outputs (tests/expected/, see the module docstring) ------------------------------------

EXPECTED_DIR = Path(__file__).resolve().parent / "expected"
REGEN_FLAG = "--regen-expected"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(REGEN_FLAG, action="store_true", default=False,
                     help="rewrite the golden files in tests/expected/ from the current code; the tests that "
                          "regenerate one are reported as skipped, never as passed")


def _json_ready(value: Any) -> Any:
    """A JSON-ready copy: numpy scalars and arrays become Python numbers and lists, tuples lists."""
    if isinstance(value, Mapping):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"expected(): {type(value).__name__} cannot go into a JSON golden file")


def _tolerance(spec: float | Mapping[str, float], key: str) -> float:
    return float(spec.get(key, 0.0)) if isinstance(spec, Mapping) else float(spec)


def _json_problems(want: Any, got: Any, rtol: float, atol: float, where: str) -> list[str]:
    if isinstance(want, dict) and isinstance(got, dict):
        if set(want) != set(got):
            return [f"{where}: keys {sorted(got)}, expected {sorted(want)}"]
        return [p for k in sorted(want) for p in _json_problems(want[k], got[k], rtol, atol, f"{where}.{k}")]
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{where}: {len(got)} items, expected {len(want)}"]
        return [p for i, (w, g) in enumerate(zip(want, got)) for p in _json_problems(w, g, rtol, atol, f"{where}[{i}]")]
    numbers = (int, float)
    if (isinstance(want, numbers) and isinstance(got, numbers) and not isinstance(want, bool)
            and not isinstance(got, bool) and (rtol or atol)):
        if abs(got - want) <= atol + rtol * abs(want) or (want != want and got != got):  # NaN matches NaN
            return []
        return [f"{where}: {got!r}, expected {want!r} (|diff| {abs(got - want):.3g} > atol {atol:g} + rtol {rtol:g})"]
    if type(want) is not type(got) or (want != got and not (want != want and got != got)):
        return [f"{where}: {got!r}, expected {want!r} (exact)"]
    return []


def _json_keyed(want: Any, got: dict, rtol: float | Mapping[str, float],
                atol: float | Mapping[str, float]) -> list[str]:
    """The problems of a JSON golden file, with the tolerances of each top-level key."""
    if not isinstance(want, dict) or set(want) != set(got):
        return [f"keys {sorted(got)}, expected {sorted(want) if isinstance(want, dict) else want!r}"]
    return [p for k in sorted(want) for p in _json_problems(want[k], got[k], _tolerance(rtol, k), _tolerance(atol, k), k)]


def _npz_problems(want: dict[str, np.ndarray], got: dict[str, np.ndarray], rtol: float | Mapping[str, float],
                  atol: float | Mapping[str, float]) -> list[str]:
    problems = []
    if set(want) != set(got):
        problems.append(f"keys {sorted(got)}, expected {sorted(want)}")
    for k in sorted(set(want) & set(got)):
        w, g = want[k], got[k]
        if w.dtype != g.dtype or w.shape != g.shape:
            problems.append(f"{k}: {g.dtype} {g.shape}, expected {w.dtype} {w.shape}")
            continue
        r, a = _tolerance(rtol, k), _tolerance(atol, k)
        try:
            if (r or a) and (np.issubdtype(w.dtype, np.number)):
                np.testing.assert_allclose(g, w, rtol=r, atol=a, err_msg=k)
            else:
                np.testing.assert_array_equal(g, w, err_msg=f"{k} (exact)", strict=True)
        except AssertionError as e:
            problems.append(str(e).strip())
    return problems


class Expected:
    """The :func:`expected` fixture's callable (module docstring)."""

    def __init__(self, directory: Path, regen: bool) -> None:
        self.directory, self.regen, self.used = directory, regen, False

    def __call__(self, name: str, values: Mapping[str, Any], *, rtol: float | Mapping[str, float] = 0.0,
                 atol: float | Mapping[str, float] = 0.0) -> None:
        """Compare ``values`` (key -> array / number / string / list) with ``tests/expected/<name>``.

        ``.npz``: every value an array (dtype and shape must match); ``.json``: JSON-ready values
        (numpy scalars and arrays are converted). ``rtol`` / ``atol``: one tolerance for every numeric
        value, or a dict per top-level key (keys left out: exact). Both 0 (the default): exact.
        """
        __tracebackhide__ = True  # a mismatch is reported at the test's line
        if self.used:
            raise RuntimeError("expected() is called once per test: put every value into one file")
        self.used = True
        path = self.directory / name
        if path.suffix not in (".npz", ".json") or path.parent != self.directory:
            raise ValueError(f"expected(): a plain file name ending in .npz or .json. Got {name!r}")
        if not isinstance(values, Mapping) or not values:
            raise TypeError("expected(): values must be a non-empty dict of name -> value")
        for spec in (rtol, atol):
            unknown = set(spec) - set(values) if isinstance(spec, Mapping) else set()
            if unknown:
                raise KeyError(f"expected(): tolerances for unknown keys {sorted(unknown)}")
        npz = path.suffix == ".npz"
        if npz:
            actual = {str(k): np.asarray(v) for k, v in values.items()}
            bad = sorted(k for k, a in actual.items() if a.dtype == object)
            if bad:
                raise TypeError(f"expected(): {bad} are object arrays; .npz golden files hold plain arrays")
        else:
            actual = _json_ready(values)
        shown = path.relative_to(REPO) if REPO in path.parents else path
        if self.regen or not path.is_file():
            missing = not path.is_file()
            changed = self._write(path, actual, npz)
            if not self.regen:
                pytest.fail(f"{shown} did not exist: written from the current output. Review it, commit it and "
                            f"rerun (a missing golden file is a failure, never a pass)", pytrace=False)
            pytest.skip(f"{REGEN_FLAG}: regenerated {shown} "
                        f"({'new' if missing else 'changed' if changed else 'unchanged, bytes kept'})")
        want = self._load(path, npz)
        problems = _npz_problems(want, actual, rtol, atol) if npz else _json_keyed(want, actual, rtol, atol)
        if problems:
            raise AssertionError(f"{shown} differs from the current output:\n" + "\n".join(problems)
                                 + f"\nIf the change is intended: pytest {REGEN_FLAG}, review `git diff {shown}`, "
                                   f"commit it")

    @staticmethod
    def _load(path: Path, npz: bool) -> Any:
        if npz:
            with np.load(path, allow_pickle=False) as f:
                return {k: f[k] for k in f.files}
        return json.loads(path.read_text(encoding="utf-8"))

    def _write(self, path: Path, actual: Any, npz: bool) -> bool:
        """Write ``actual`` unless the file already holds exactly it; True when the bytes changed."""
        if path.is_file():
            old = self._load(path, npz)
            if not (_npz_problems(old, actual, 0.0, 0.0) if npz else _json_keyed(old, actual, 0.0, 0.0)):
                return False
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        if npz:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **actual)
        else:
            tmp.write_text(json.dumps(actual, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, path)
        back = self._load(path, npz)  # the file must hold the values exactly (no lossy serialisation)
        lost = _npz_problems(back, actual, 0.0, 0.0) if npz else _json_keyed(back, actual, 0.0, 0.0)
        if lost:
            raise AssertionError(f"{path}: the written golden file does not read back exactly: {lost}")
        return True


@pytest.fixture
def expected(request: pytest.FixtureRequest) -> Expected:
    """``expected(name, values, *, rtol=0, atol=0)``: compare ``values`` with ``tests/expected/<name>``,
    or (re)write it: a missing file fails the test, ``--regen-expected`` skips it (module docstring)."""
    return Expected(EXPECTED_DIR, bool(request.config.getoption(REGEN_FLAG)))
