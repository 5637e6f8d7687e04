"""Row-by-row differences between two paper-experiment reports (REPORT.md), timings aside.

    python tools/diff_paper_reports.py OLD/REPORT.md NEW/REPORT.md

Compares what the numbers say: every table row (cells of timing columns, whose header names
ms or seconds, left out; tables of timings only, the runtime table and the run time, left
out), the bullet lines without timings (first-plan costs, the checklist) and the *Measured*
sentences. Rows are matched by their section, the table's header and their first cell(s), so
a row present in one report only is a difference too. Prints one line per difference and exits
1 if any, 0 if none. `--compare` of `diagrams.campaign` cannot do this: the reports of the
paper experiments before they ran on the campaign engine have no campaign directories.
"""

import argparse
import re
import sys
from pathlib import Path
from typing import Dict, List, Tuple

TIMING = re.compile(r"\bms\b|second|wall", re.IGNORECASE)
# Sections renamed since: the old name matches the new.
SECTION_ALIASES = {
    "Issue checklist (computed from the numbers above)": (
        "Reproduction checklist (computed from the numbers above)"
    ),
}


def _cells(line: str) -> List[str]:
    # Cells are joined by " | "; a cell may hold "||u-u0||".
    return [c.strip() for c in line.strip()[1:-1].split(" | ")]


def report_rows(text: str) -> Dict[Tuple, Tuple[str, ...]]:
    """{(section, label, header, key): cells} of the report's numbers, timings left out (see
    the module docstring). `key` is the row's first cell, and its second when that names a
    predictor; repeated keys get a counter."""
    rows: Dict[Tuple, Tuple[str, ...]] = {}
    section, label = "", ""
    header: List[str] = []
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("## "):
            section, label, header = line[3:].strip(), "", []
            section = SECTION_ALIASES.get(section, section)
        elif re.fullmatch(r"\*\*[^*]+\*\*.*", line.strip()) and not line.startswith("|"):
            label = line.strip()
            label = label[: label.index("**", 2) + 2]
        elif line.startswith("|"):
            cells = _cells(line)
            if i + 1 < len(lines) and lines[i + 1].startswith("|---"):
                header = cells
                continue
            if set(line.replace("|", "").strip()) <= {"-"} or not header:
                continue
            key_cells = 2 if len(header) > 1 and header[1] == "predictor" else 1
            keep = [k for k, name in enumerate(header) if not TIMING.search(name)]
            if len(keep) <= key_cells:
                continue  # A table of timings.
            key = tuple(cells[:key_cells])
            base = (section, label, tuple(header[k] for k in keep), key)
            n = 0
            while base + (n,) in rows:
                n += 1
            rows[base + (n,)] = tuple(cells[k] for k in keep if k < len(cells))
        elif (line.startswith("- ") and not TIMING.search(line)) or line.startswith("*Measured"):
            base = (section, label, "line", (line.split(":")[0],))
            n = 0
            while base + (n,) in rows:
                n += 1
            rows[base + (n,)] = (line,)
        elif not line.strip():
            continue
    return rows


def diff_reports(old: str, new: str) -> List[str]:
    """One line per row that differs, or is in one report only."""
    a, b = report_rows(old), report_rows(new)
    out = []
    for key in list(a) + [k for k in b if k not in a]:
        where = " / ".join(str(p) for p in (key[0], key[1], " ".join(key[3])) if p)
        if key not in b:
            out.append(f"only in OLD: {where}: {' | '.join(a[key])}")
        elif key not in a:
            out.append(f"only in NEW: {where}: {' | '.join(b[key])}")
        elif a[key] != b[key]:
            header = key[2] if key[2] != "line" else ("line",) * len(a[key])
            changed = [
                f"{name}: {x} -> {y}" for name, x, y in zip(header, a[key], b[key]) if x != y
            ]
            out.append(f"differs: {where}: " + "; ".join(changed))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    args = p.parse_args(argv)
    lines = diff_reports(args.old.read_text(), args.new.read_text())
    for line in lines:
        print(line)
    print(f"{len(lines)} difference(s)", file=sys.stderr)
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
