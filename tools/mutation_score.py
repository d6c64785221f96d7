"""Score of a finished ``mutmut run`` (``make mutation``): killed / non-equivalent, per module and overall.

Reads mutmut's results in mutants/ and the table of equivalent mutants in docs/mutation.md (rows
``| `mutant name` | `the mutated line` | why |``). A listed mutant whose mutated line no longer matches
(the source changed and mutmut renumbered) is reported as stale and counted as not equivalent, so an
old table can only lower the score. Timeouts count as killed (the mutant made the tests hang). Prints
every survivor that is not listed, with its diff, so the next test to write is on screen.

Usage: .venv/bin/python tools/mutation_score.py [--min 90] [--docs docs/mutation.md] [--quiet]
Exit status 1 when the overall score is below --min.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import Counter
from pathlib import Path

ROW = re.compile(r"^\|\s*`(?P<name>mtd\.[^`]+)`\s*\|\s*`(?P<line>[^`]*)`\s*\|(?P<why>.*)\|\s*$")


def equivalents(docs: Path) -> dict[str, tuple[str, str]]:
    """Mutant name -> (mutated line, reason) from the docs' table."""
    out: dict[str, tuple[str, str]] = {}
    for line in docs.read_text(encoding="utf-8").splitlines():
        m = ROW.match(line.strip())
        if m:
            out[m["name"]] = (m["line"].replace("\\|", "|").strip(), m["why"].strip())
    return out


def mutated_line(diff: str) -> str:
    """The first added line of a mutant's diff, whitespace-collapsed (the table's key)."""
    for line in diff.splitlines():
        if line.startswith("+") and not line.startswith("+++"):
            return " ".join(line[1:].split())
    return ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--min", type=float, default=90.0, help="lowest acceptable overall score, percent")
    ap.add_argument("--docs", type=Path, default=Path("docs/mutation.md"), help="the table of equivalents")
    ap.add_argument("--quiet", action="store_true", help="no diffs, only the counts and the names")
    args = ap.parse_args(argv)

    from mutmut.configuration import config
    from mutmut.mutation.data import SourceFileMutationData
    from mutmut.mutation.diff_apply import get_diff_for_mutant
    from mutmut.stats import status_by_exit_code

    if not Path("mutants").is_dir():
        print("no mutants/ folder: run `make mutation` first", file=sys.stderr)
        return 2
    listed = equivalents(args.docs) if args.docs.exists() else {}
    total: Counter[str] = Counter()
    rows, open_survivors, stale = [], [], []
    for pattern in config().only_mutate:
        path = Path(pattern)
        data = SourceFileMutationData(path=path)
        data.load()
        counts: Counter[str] = Counter()
        for name, code in sorted(data.exit_code_by_key.items()):
            status = status_by_exit_code[code]
            if status in ("killed", "timeout", "caught by type check"):
                counts["killed"] += 1
                counts["timeout"] += status == "timeout"
                continue
            if status == "not checked":
                counts["not checked"] += 1
                continue
            diff = get_diff_for_mutant(name, path=str(path))
            line = mutated_line(diff)
            if name in listed and listed[name][0] == line:
                counts["equivalent"] += 1
                continue
            if name in listed:
                stale.append((name, listed[name][0], line))
            counts["survived"] += 1
            open_survivors.append((name, status, diff))
        counts["generated"] = len(data.exit_code_by_key)
        total.update(counts)
        rows.append((str(path), counts))

    def score(c: Counter[str]) -> str:
        denom = c["generated"] - c["equivalent"] - c["not checked"]
        return f"{100.0 * c['killed'] / denom:5.1f} %" if denom else "    -"

    print(f"{'module':22} {'generated':>9} {'killed':>7} {'(timeout)':>9} {'survived':>8} {'equivalent':>10} "
          f"{'unchecked':>9}  score (killed / checked non-equivalent)")
    for path, c in rows + [("total", total)]:
        print(f"{path:22} {c['generated']:9d} {c['killed']:7d} {c['timeout']:9d} {c['survived']:8d} "
              f"{c['equivalent']:10d} {c['not checked']:9d}  {score(c)}")
    for name, was, now in stale:
        print(f"stale equivalent {name}: listed `{was}`, now `{now}`")
    for name, status, diff in open_survivors:
        print(f"\n{status}: {name}" + ("" if args.quiet else "\n" + diff))
    denom = total["generated"] - total["equivalent"] - total["not checked"]
    overall = 100.0 * total["killed"] / denom if denom else 0.0
    print(f"\nmutation score {overall:.1f} % ({total['killed']} killed of {denom} checked non-equivalent; "
          f"{total['equivalent']} equivalent, {total['survived']} survived; {total['not checked']} not checked: "
          f"outside MUTATION_TARGETS or not reached)")
    return 0 if overall >= args.min else 1


if __name__ == "__main__":
    sys.exit(main())
