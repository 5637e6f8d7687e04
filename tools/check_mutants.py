"""Injects known deliberate bugs into a scratch copy of the repository and runs the tests that
must catch them (M1-M4, the filter's known failure modes, and its other guards).

    python tools/check_mutants.py            # all mutants
    python tools/check_mutants.py M1 M4      # some

Each mutant is an exact text replacement in one file; the script fails loudly if the text is not
found (the code moved: update the mutant). A mutant is "caught" when its tests fail. Exit status:
0 when every mutant is caught, 1 otherwise. The working tree is never modified.
"""

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FAST = ["tests/test_cbf.py", "tests/test_filter_guards.py", "tests/test_safety_filter.py"]

# name: (file, original text, mutated text, tests, what the bug is)
MUTANTS = {
    "M1-most-unsafe": (
        "nerfcbf_drake/safety/search.py",
        "        k = int(np.argmin(h_next))\n        if h_next[k] < self.best_h:",
        "        k = int(np.argmax(h_next))\n"
        "        if h_next[k] > self.best_h or self.best_h == np.inf:",
        FAST,
        "the infeasible fallback keeps the most unsafe candidate",
    ),
    "M1-no-brake": (
        "nerfcbf_drake/safety/search.py",
        "        if h_brake <= best_h + TIE_TOLERANCE or not np.isfinite(best_h):",
        "        if not np.isfinite(best_h):",
        FAST,
        "the infeasible fallback never weighs braking",
    ),
    "ties": (
        "nerfcbf_drake/safety/search.py",
        "h_brake <= best_h + TIE_TOLERANCE",
        "h_brake < best_h",
        FAST,
        "braking loses ties (the first candidate, 0.8 u0, wins)",
    ),
    "settle-uncertified": (
        "nerfcbf_drake/safety/search.py",
        "        band = (h <= evaluate.threshold) & (distance <= evaluate.safe_distance"
        " + tolerance)",
        "        band = distance <= evaluate.safe_distance + tolerance",
        ["tests/test_boundary_search.py"] + FAST,
        "the boundary search's warm-start rule applies a command that is not certified",
    ),
    "M2": (
        "nerfcbf_drake/nerf/map.py",
        "            self._renderer = renderer\n",
        "            pass\n",
        ["tests/test_nerf_slam.py::test_a_commit_publishes_the_new_field_to_the_predictor"],
        "a mapping commit bumps the version but never publishes the new renderer",
    ),
    "M3-no-axis-branch": (
        "nerfcbf_drake/safety/barrier.py",
        "        crosses = ahead & (delta_C[:, 2] + self.margin >= nearest)",
        "        crosses = np.zeros(len(delta_C), dtype=bool)",
        FAST,
        "the crossing check without its optical-axis branch",
    ),
    "M3-nan-patch-free": (
        "nerfcbf_drake/safety/barrier.py",
        "            crosses[i] = bool(np.all(np.isnan(patch)))",
        "            crosses[i] = False",
        FAST,
        "an all-NaN patch read as free",
    ),
    "M4": (
        "nerfcbf_drake/safety/search.py",
        "        rng = np.random.default_rng([cfg.seed, int(step_index)])\n        h_brake = None",
        "        rng = np.random.default_rng([cfg.seed])\n        h_brake = None",
        FAST,
        "the candidate seed ignores the step index",
    ),
    "no-margin": (
        "nerfcbf_drake/safety/barrier.py",
        "        self.margin = max(self.d_c, self.body_radius)",
        "        self.margin = 0.0",
        FAST,
        "the crossing check ignores body radius and d_c (the old check)",
    ),
    "no-observation-cap": (
        "nerfcbf_drake/safety/barrier.py",
        "            mins = np.minimum(mins, bound + OBSERVATION_SLACK)",
        "            pass",
        FAST,
        "predictions are not capped by the observed surfaces",
    ),
    "nan-brake": (
        "nerfcbf_drake/robots/dynamics.py",
        "        if not np.all(np.isfinite(state[3:6])):",
        "        if False:",
        ["tests/test_filter_guards.py", "tests/test_dynamics.py"],
        "the double integrator's brake is computed from a NaN velocity",
    ),
}


def run(name, scratch):
    path, original, mutated, tests, what = MUTANTS[name]
    target = scratch / path
    text = target.read_text()
    if text.count(original) != 1:
        raise SystemExit(
            f"{name}: the original text occurs {text.count(original)} times in "
            f"{path}; update the mutant"
        )
    target.write_text(text.replace(original, mutated))
    try:
        result = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests],
            cwd=scratch,
            capture_output=True,
            text=True,
        )
    finally:
        target.write_text(text)
    caught = result.returncode != 0
    last = (result.stdout.strip().splitlines() or [""])[-1]
    print(f"{name:20s} {'caught' if caught else 'SURVIVED':8s} {what}  [{last}]", flush=True)
    return caught


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", choices=[[], *MUTANTS], default=[])
    names = parser.parse_args().names or list(MUTANTS)
    with tempfile.TemporaryDirectory(prefix="mutants-") as tmp:
        scratch = Path(tmp) / "repo"
        shutil.copytree(
            ROOT,
            scratch,
            ignore=shutil.ignore_patterns(
                ".git", "__pycache__", "*.egg-info", "build", ".pytest_cache", "mutants"
            ),
        )
        caught = [run(name, scratch) for name in names]
    print(f"{sum(caught)}/{len(caught)} mutants caught")
    return 0 if all(caught) else 1


if __name__ == "__main__":
    sys.exit(main())
