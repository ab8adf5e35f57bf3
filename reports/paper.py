"""The paper's Table 1 as it reports it: the numbers a reproduction is read against.

Wang et al. (AAAI 2024), Table 1: average meta-train and meta-test success rate (%) on the eight ML1 tasks,
mean ± standard error over three seeds, at the paper's budget and ML1 protocol. Transcribed from the paper's
text (shared/seeds/000_1d3090884bfc863e.txt, "Table 1"); tests/test_paper_table.py checks every entry
against that text. `PAPER_TABLE1` is their one home; `build_paper_table1` lays them out as our Table 1's ML1
block, so a reader can put the two side by side.
"""

from __future__ import annotations

from reports.labels import ML1_ENVS, PAPER_METHOD_ORDER, env_label, method_label
from reports.render import Cell, Row, Table
from reports.tables import SUBCOLUMNS, cell_text, mark_best, tie_rule

PAPER_SEEDS = 3
"""Seeds per cell of the paper's Table 1 ("across three random seeds")."""

PAPER_TABLE1: dict[tuple[str, str], tuple[float, float, float, float]] = {
    # (method, env): (train mean, train SE, test mean, test SE), success rate in %
    ("rl2", "door-unlock"): (19.80, 5.41, 20.60, 5.61),
    ("rl2", "faucet-close"): (18.00, 14.34, 13.27, 10.24),
    ("rl2", "door-close"): (90.27, 7.33, 91.80, 6.35),
    ("rl2", "button-press"): (39.93, 4.72, 39.27, 5.74),
    ("varibad", "door-unlock"): (94.10, 2.53, 95.30, 2.78),
    ("varibad", "faucet-close"): (99.47, 0.46, 99.80, 0.00),
    ("varibad", "door-close"): (93.73, 7.37, 88.73, 15.95),
    ("varibad", "button-press"): (95.00, 1.74, 94.13, 2.02),
    ("ccm", "door-unlock"): (24.67, 18.20, 21.73, 15.02),
    ("ccm", "faucet-close"): (52.80, 17.03, 53.20, 17.17),
    ("ccm", "door-close"): (80.47, 33.83, 79.53, 35.45),
    ("ccm", "button-press"): (41.07, 32.13, 35.27, 32.86),
    ("pearl", "door-unlock"): (90.20, 6.39, 90.40, 4.21),
    ("pearl", "faucet-close"): (99.67, 0.42, 99.87, 0.23),
    ("pearl", "door-close"): (92.70, 5.13, 94.80, 4.85),
    ("pearl", "button-press"): (89.00, 1.06, 89.93, 1.62),
    ("sfc", "door-unlock"): (16.93, 7.17, 17.00, 11.64),
    ("sfc", "faucet-close"): (1.40, 1.51, 1.27, 1.30),
    ("sfc", "door-close"): (51.13, 50.04, 52.67, 50.21),
    ("sfc", "button-press"): (61.27, 9.64, 61.27, 9.41),
    ("metacard", "door-unlock"): (99.73, 0.31, 99.93, 0.12),
    ("metacard", "faucet-close"): (100.00, 0.00, 99.93, 0.12),
    ("metacard", "door-close"): (98.20, 3.12, 98.87, 1.96),
    ("metacard", "button-press"): (98.53, 0.99, 98.07, 1.55),
    ("rl2", "plate-slide"): (37.27, 4.00, 44.60, 2.82),
    ("rl2", "door-lock"): (12.33, 14.70, 6.33, 6.30),
    ("rl2", "handle-press"): (46.80, 1.64, 48.00, 15.87),
    ("rl2", "plate-slide-back"): (0.00, 0.00, 0.00, 0.00),
    ("varibad", "plate-slide"): (72.07, 3.70, 69.13, 7.70),
    ("varibad", "door-lock"): (47.13, 38.12, 42.53, 38.69),
    ("varibad", "handle-press"): (79.87, 34.87, 83.07, 29.33),
    ("varibad", "plate-slide-back"): (73.13, 16.07, 73.40, 22.19),
    ("ccm", "plate-slide"): (9.53, 8.73, 10.27, 9.70),
    ("ccm", "door-lock"): (68.93, 23.55, 66.60, 30.38),
    ("ccm", "handle-press"): (79.13, 13.12, 79.53, 18.13),
    ("ccm", "plate-slide-back"): (0.00, 0.00, 0.00, 0.00),
    ("pearl", "plate-slide"): (76.40, 10.53, 74.30, 13.83),
    ("pearl", "door-lock"): (55.95, 41.87, 53.10, 48.56),
    ("pearl", "handle-press"): (99.07, 0.64, 99.33, 0.31),
    ("pearl", "plate-slide-back"): (88.87, 3.21, 88.20, 7.99),
    ("sfc", "plate-slide"): (64.13, 7.60, 55.73, 5.26),
    ("sfc", "door-lock"): (54.13, 4.73, 55.33, 9.26),
    ("sfc", "handle-press"): (37.87, 20.61, 34.27, 20.34),
    ("sfc", "plate-slide-back"): (2.27, 2.20, 3.27, 1.70),
    ("metacard", "plate-slide"): (89.80, 2.82, 89.33, 3.63),
    ("metacard", "door-lock"): (98.93, 1.68, 97.67, 3.70),
    ("metacard", "handle-press"): (99.87, 0.23, 99.93, 0.12),
    ("metacard", "plate-slide-back"): (92.00, 2.43, 92.33, 0.61),
}


def build_paper_table1(decimals: int = 2) -> Table:
    """`PAPER_TABLE1` in our Table 1's layout: the paper's row order, a Train and a Test column per ML1 task,
    the best mean of each column in bold by our rule (`mark_best`; every row is a meta-RL method)."""
    columns = []
    for env in ML1_ENVS:
        for split in range(len(SUBCOLUMNS)):
            column = []
            for method in PAPER_METHOD_ORDER:
                mean, se = PAPER_TABLE1[(method, env)][2 * split : 2 * split + 2]
                column.append(Cell(cell_text(mean, se, PAPER_SEEDS, decimals), mean))
            columns.append(mark_best(column, decimals))
    rows = tuple(
        Row(method_label(method), tuple(column[r] for column in columns)) for r, method in enumerate(PAPER_METHOD_ORDER)
    )
    caption = (
        f"As reported by the paper (its Table 1): meta-train and meta-test success rate (%) on ML1, mean ± standard"
        f" error over {PAPER_SEEDS} seeds at the paper's budget, not at this page's; {tie_rule(decimals)}."
    )
    return Table(
        caption=caption,
        label="tab:paper-table1",
        row_header="Method",
        groups=tuple(env_label(env) for env in ML1_ENVS),
        subcolumns=SUBCOLUMNS,
        rows=rows,
    )
