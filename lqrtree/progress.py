"""Progress bars on stderr (tqdm), off with --quiet."""
from __future__ import annotations

import sys

from tqdm import tqdm


class BuildProgress:
    """Shows samples drawn, nodes, and the run of consecutive covered/failed samples that ends
    the build when it reaches MAXITER (the bar's fill)."""

    def __init__(self, max_iter: int, disable: bool = False):
        self.bar = tqdm(total=max_iter, desc="build", unit="streak", file=sys.stderr,
                        disable=disable, dynamic_ncols=True, leave=True,
                        bar_format="{desc}: {bar} {n_fmt}/{total_fmt} consecutive | {postfix} [{elapsed}]")

    def update(self, rep, streak: int, max_iter: int) -> None:
        if self.bar.disable:             # --quiet: nothing to show, nothing to compute
            return
        self.bar.n = min(streak, max_iter)
        br = rep.branch_rate(max_iter=max_iter)
        self.bar.set_postfix_str(f"samples {rep.samples}, nodes {rep.nodes}, failed {rep.samples_failed}, "
                                 f"branches {100 * br['rate']:.0f}% of the last {br['window']} "
                                 f"(<= {100 * br['upper_95']:.0f}%)", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


def counter(total: int, desc: str, disable: bool = False) -> tqdm:
    return tqdm(total=total, desc=desc, file=sys.stderr, disable=disable, dynamic_ncols=True)
