"""Mutation check: inject each bug of a fixed list into a copy of the tree, run the tests meant
to notice it, report caught / survived.

    python experiments/mutation_check.py                  # the whole list (~15 min, 2 cores)
    python experiments/mutation_check.py --list           # ids, areas, the bug each models
    python experiments/mutation_check.py --only ID [ID ...] | --area AREA [AREA ...]

The list is :data:`nmr6d.study.mutants.MUTATIONS` (id, file, an exact snippet that must occur
once and its replacement, area, the bug it models, the tests to run); the machinery is
:mod:`nmr6d.study.mutation`. First the selected tests run on the unmutated copy: if one fails
there the check stops (exit 2), since its results would mean nothing. Then per mutation its
tests run on a copy holding the mutated file (``-x``, ``--timeout`` seconds; a timeout counts
as caught and is reported as such); the tree itself is never written. A full run prints the
table and writes ``experiments/results/mutation_check.md`` / ``.json`` (``--out`` for another
folder); a run of ``--only`` / ``--area`` prints it and writes only with ``--out``. A snippet
that no longer applies (the code was rewritten) is an error naming the mutation (exit 2).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from nmr6d.fsutil import atomic_write_text
from nmr6d.study.mutants import MUTATIONS
from nmr6d.study.mutation import MutationError, run_check, select

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    ap.add_argument("--only", nargs="+", metavar="ID", help="run these mutations only")
    ap.add_argument("--area", nargs="+", metavar="AREA", help="run these areas only")
    ap.add_argument("--jobs", type=int, default=1,
                    help="mutations run in parallel, each in its own copy (default 1)")
    ap.add_argument("--timeout", type=float, default=300.0,
                    help="seconds per mutation's tests (default 300; a timeout counts as "
                         "caught)")
    ap.add_argument("--out", default=None,
                    help="folder for mutation_check.md / .json (default: experiments/results "
                         "for a full run; nothing written for a partial one)")
    args = ap.parse_args(argv)
    # a kill ends the check like Ctrl-C: the running tests are stopped, the copies removed
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        chosen = select(MUTATIONS, args.only, args.area)
        if args.list:
            for m in chosen:
                print(f"{m.id:<30} {m.area:<18} {m.file}: {m.bug}")
            print(f"{len(chosen)} mutations")
            return 0
        if args.jobs < 1:
            raise MutationError(f"--jobs must be >= 1, got {args.jobs}")
        rep = run_check(chosen, ROOT, jobs=args.jobs, timeout=args.timeout,
                        log=lambda s: print(s, flush=True))
    except MutationError as e:
        print(f"mutation_check: error: {e}", file=sys.stderr)
        return 2
    rep.command = " ".join(["python experiments/mutation_check.py",
                            *(argv if argv is not None else sys.argv[1:])])
    print()
    print(rep.table())
    partial = bool(args.only or args.area)
    out = Path(args.out) if args.out else (None if partial else RESULTS)
    if out is not None:
        atomic_write_text(out / "mutation_check.md", "# Mutation check\n\n" + rep.table()
                          + "\n")
        atomic_write_text(out / "mutation_check.json", json.dumps(rep.to_json(), indent=1)
                          + "\n")
        print(f"\nwritten: {out / 'mutation_check.md'}, {out / 'mutation_check.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
