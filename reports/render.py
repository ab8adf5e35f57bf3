"""A results table as data, and its Markdown, LaTeX and HTML renderings.

Layout (the paper's Table 1): a row header column, then column *groups* (one per env)
each split into the same *subcolumns* (Train, Test). Cells hold already formatted text
(ASCII hyphen-minus for negatives) and whether they are the best of their column;
renderers only mark, escape and typeset: LaTeX gets a math minus (``$-$``) and ``$\\pm$``,
HTML a Unicode minus (U+2212) in a UTF-8 document, Markdown stays as formatted (plain text
that other tools can parse back). The caption is the caption's text only: LaTeX and HTML
number tables themselves.
"""

from __future__ import annotations

import html
import re
from collections.abc import Sequence
from dataclasses import dataclass

MISSING = "—"
"""Text of a cell without data; never 0."""
GROUP_MARKS = "†‡"
"""Footnote marks a column group's label may end with (``labels.REVEALED_MARK``)."""


@dataclass(frozen=True)
class Cell:
    """One table entry."""

    text: str
    """Formatted value, e.g. ``"99.73 ± 0.31"``, or ``MISSING``."""
    value: float | None = None
    """The number the column is ranked by (a mean, an IQM); None when missing or unranked."""
    best: bool = False
    """Marked (bold) as the best of its column."""


@dataclass(frozen=True)
class Row:
    label: str
    cells: tuple[Cell, ...]
    """len(groups) * len(subcolumns) cells, group-major: (g0 s0, g0 s1, g1 s0, ...)."""


@dataclass(frozen=True)
class Table:
    caption: str
    """Text only, without a "Table N:" prefix (LaTeX's ``\\caption`` and readers add it)."""
    label: str
    """Cross-reference key, e.g. ``"tab:table1"`` (LaTeX ``\\label``, HTML ``id``)."""
    row_header: str
    groups: tuple[str, ...]
    subcolumns: tuple[str, ...]
    rows: tuple[Row, ...]
    notes: tuple[str, ...] = ()
    """Lines printed under the table (why a cell is missing, how cells were computed)."""

    def __post_init__(self) -> None:
        width = len(self.groups) * len(self.subcolumns)
        for row in self.rows:
            if len(row.cells) != width:
                raise ValueError(f"row {row.label!r} has {len(row.cells)} cells, expected {width}")

    def column(self, group: str, subcolumn: str) -> tuple[Cell, ...]:
        """The cells of one column, top to bottom; ``group`` with or without its footnote mark (`GROUP_MARKS`)."""
        bare = [g.rstrip(GROUP_MARKS) for g in self.groups]
        position = self.groups.index(group) if group in self.groups else bare.index(group)
        index = position * len(self.subcolumns) + self.subcolumns.index(subcolumn)
        return tuple(row.cells[index] for row in self.rows)


def to_markdown(table: Table) -> str:
    """GitHub Markdown; the two header levels are joined ("Door-Close Train"), best cells **bold**."""
    header = [table.row_header] + [f"{group} {sub}" for group in table.groups for sub in table.subcolumns]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "---|" + "---:|" * (len(header) - 1),
    ]
    for row in table.rows:
        cells = [f"**{cell.text}**" if cell.best else cell.text for cell in row.cells]
        lines.append("| " + " | ".join([row.label, *cells]) + " |")
    lines += ["", table.caption]
    lines += [f"- {note}" for note in table.notes]
    return "\n".join(lines) + "\n"


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "±": r"$\pm$",
    "²": r"$^2$",
    "—": "---",
    "†": r"\textsuperscript{\dag}",
    "−": r"$-$",
}


_NEGATIVE = re.compile(r"(?<![\w.])-(?=\d)")
"""A hyphen-minus that starts a number ("-0.46", "[-1.00, ..."), not one inside a word ("Door-Close")."""


def _latex(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(char, char) for char in text)


def _latex_cell(text: str) -> str:
    """A cell's text in LaTeX, negatives with a math minus (a hyphen is too short)."""
    return "$-$".join(_latex(part) for part in _NEGATIVE.split(text))


def _html_cell(text: str) -> str:
    return "\u2212".join(html.escape(part) for part in _NEGATIVE.split(text))


def to_latex(table: Table) -> str:
    """A ``table`` float with a booktabs ``tabular`` (needs ``\\usepackage{booktabs}``),
    ``\\caption`` (above the table, with the notes) and ``\\label``; best cells in
    ``\\textbf{}``; ASCII-only output."""
    n_sub = len(table.subcolumns)
    spec = "l" + ("c" * n_sub) * len(table.groups)
    group_header = " & ".join([""] + [rf"\multicolumn{{{n_sub}}}{{c}}{{{_latex(group)}}}" for group in table.groups])
    rules = " ".join(rf"\cmidrule(lr){{{2 + i * n_sub}-{1 + (i + 1) * n_sub}}}" for i in range(len(table.groups)))
    sub_header = " & ".join(
        [_latex(table.row_header)] + [_latex(sub) for _ in table.groups for sub in table.subcolumns]
    )
    caption = " ".join([table.caption, *table.notes])
    lines = [
        r"% needs \usepackage{booktabs}",
        r"\begin{table}[t]",
        r"\centering",
        rf"\caption{{{_latex(caption)}}}",
        rf"\label{{{table.label}}}",
        rf"\begin{{tabular}}{{{spec}}}",
        r"\toprule",
        group_header + r" \\",
        rules,
        sub_header + r" \\",
        r"\midrule",
    ]
    for row in table.rows:
        cells = [rf"\textbf{{{_latex_cell(c.text)}}}" if c.best else _latex_cell(c.text) for c in row.cells]
        lines.append(" & ".join([_latex(row.label), *cells]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


HTML_STYLE = (
    "table{border-collapse:collapse;margin:1em 0;font-variant-numeric:tabular-nums}"
    "caption{caption-side:top;text-align:left;max-width:60em;padding-bottom:.5em}"
    "th,td{padding:.2em .6em}"
    "thead th{text-align:center;font-weight:normal}"
    "thead tr:first-child th{border-top:2px solid}"
    "thead th[rowspan],thead tr:last-child th{border-bottom:1px solid}"
    "thead th[colspan]{background:linear-gradient(currentColor,currentColor) center bottom/calc(100% - .8em) 1px"
    " no-repeat}"
    "tbody th{text-align:left;font-weight:normal}"
    "td{text-align:right}"
    "td b{font-weight:bold}"
    "tbody tr:last-child th,tbody tr:last-child td{border-bottom:2px solid}"
    "tfoot td{text-align:left;font-size:.85em;padding-top:.4em}"
)
"""The HTML tables' embedded style sheet (no external resource): booktabs rules (a heavy top and bottom
rule, a light rule under the header and a trimmed one under each column group, none between rows),
row labels left, numbers right-aligned in tabular figures, the caption above, the notes small below."""


def to_html(table: Table) -> str:
    """A standalone UTF-8 HTML document holding one ``<table>`` (`html_document`)."""
    return html_document([table])


def html_document(tables: Sequence[Table]) -> str:
    """One UTF-8 HTML document (``<meta charset="utf-8">``: MLflow's artifact preview and browsers would
    otherwise guess Latin-1 and show "Â±") holding every table in order, styled by the embedded `HTML_STYLE`
    once; the title is the first table's caption."""
    head = (
        f'<head><meta charset="utf-8"><title>{html.escape(tables[0].caption)}</title><style>{HTML_STYLE}</style></head>'
    )
    lines = ["<!DOCTYPE html>", '<html lang="en">', head, "<body>"]
    for table in tables:
        lines += _html_table(table)
    lines += ["</body>", "</html>"]
    return "\n".join(lines) + "\n"


def _html_table(table: Table) -> list[str]:
    """One ``<table>`` with a two-row header, best cells in ``<b>``, notes in its footer."""
    n_sub = len(table.subcolumns)
    esc = html.escape
    group_cells = "".join(f'<th colspan="{n_sub}">{esc(group)}</th>' for group in table.groups)
    sub_cells = "".join(f"<th>{esc(sub)}</th>" for _ in table.groups for sub in table.subcolumns)
    lines = [
        f'<table id="{esc(table.label)}">',
        f"<caption>{esc(table.caption)}</caption>",
        "<thead>",
        f'<tr><th rowspan="2">{esc(table.row_header)}</th>{group_cells}</tr>',
        f"<tr>{sub_cells}</tr>",
        "</thead>",
        "<tbody>",
    ]
    for row in table.rows:
        cells = "".join(
            f"<td><b>{_html_cell(cell.text)}</b></td>" if cell.best else f"<td>{_html_cell(cell.text)}</td>"
            for cell in row.cells
        )
        lines.append(f"<tr><th>{esc(row.label)}</th>{cells}</tr>")
    lines.append("</tbody>")
    if table.notes:
        notes = "<br>".join(esc(note) for note in table.notes)
        width = 1 + n_sub * len(table.groups)
        lines.append(f'<tfoot><tr><td colspan="{width}">{notes}</td></tr></tfoot>')
    lines.append("</table>")
    return lines


def to_csv(table: Table) -> str:
    """One line per cell: ``row,group,subcolumn,text,value,best`` (RFC 4180 quoting), for spreadsheets and
    scripts; ``value`` is the number the cell ranks by (empty when missing), ``group`` keeps its mark."""
    import csv
    import io

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["row", "group", "subcolumn", "text", "value", "best"])
    for row in table.rows:
        keys = [(g, s) for g in table.groups for s in table.subcolumns]
        for (group, sub), cell in zip(keys, row.cells, strict=True):
            writer.writerow(
                [row.label, group, sub, cell.text, "" if cell.value is None else repr(cell.value), cell.best]
            )
    return buffer.getvalue()
