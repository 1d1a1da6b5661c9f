"""Tables 1-3 (paper_figures/tables.py) against the paper's tables: rows, columns, check
marks, footnotes, rules, Table 2's printed / authors' / computed values, the booktabs
LaTeX and the Markdown structure, and the cache."""
from __future__ import annotations


import pytest
from hypothesis import given, settings, strategies as st

from paper_figures import common, tables

from _profiles import examples


# ---- expected contents, copied from the paper ------------------------------------

# Table 1: the four mark columns, the section, the references. Markdown
# escapes "*" (a footnote line "- * ..." would otherwise open a nested list).
TABLE1_MARKS = [
    ["✗", "✓", "✓", "✓"],
    ["✓", "✗", "✓", "✓"],
    ["✓", "✓", "✗", "✓"],
    ["(✓)\\*", "✗", "✗", "✓"],
    ["✓", "✗", "✗", "✓"],
    ["(✓)\\*", "(✓)†", "✓", "✓"],
    ["✓", "(✓)‡", "✓", "(✓)▽"],
    ["✓", "✓", "✓", "(✓)§"],
]
TABLE1_SECTIONS = ["IV-A", "IV-B", "IV-C", "–", "–", "–", "–", "V, VI"]
TABLE1_REFERENCES = ["Wang et al. 2022", "This paper",
                     "Fujimoto & Sugie 2000; Imura & Yoshikawa 1997",
                     "Furieri et al. 2024", "Furieri et al. 2022", "Galimberti et al. 2024",
                     "Kawano et al. 2024", "This paper"]
TEX_MARK = {"✓": r"\checkmark", "✗": r"\xmark", "(✓)\\*": r"(\checkmark)\tnote{*}",
            "(✓)†": r"(\checkmark)\tnote{$\dagger$}", "(✓)‡": r"(\checkmark)\tnote{$\ddagger$}",
            "(✓)▽": r"(\checkmark)\tnote{$\triangledown$}", "(✓)§": r"(\checkmark)\tnote{\S}"}
# The paper's tablenotes, in order, word for word.
TABLE1_FOOTNOTES = [
    ("*", "Assumes G is stable."),
    ("†", "Assumes disturbances are known and exactly measurable."),
    ("‡", "Assumes zero disturbances."),
    ("▽", "Contraction with transients due to initial conditions (see Sec. V-B); converse "
          "results only for closed loops with constant contraction metrics."),
    ("§", "Under the conditions in Theorems 4–6."),
]

# Table 2: as printed, and the authors' code's gamma = 0.95 / norm (docs/experiments.md).
TABLE2_NAMES = ["Youla-γREN", "Youla-γREN (linear)", "Youla-γREN (no filter)",
                "Residual-γREN", "Residual-LSTM"]
TABLE2_NU = ["5 × 10⁻⁴", "5 × 10⁻⁴", "–", "10⁻²", "–"]
TABLE2_GAMMA_PAPER = ["1.7", "1.7", "120", "0.15", "–"]
TABLE2_GAMMA_AUTHORS = ["1.68886", "1.68886", "115.584", "0.146474", "–"]

# Table 3.
TABLE3 = [
    ["Youla-γREN (linear)", "Youla", "Linear", "Yes"],
    ["Youla-γREN (no filter)", "Youla", "Nonlinear", "No"],
    ["Residual-γREN", "Residual", "Nonlinear", "Yes"],
]


def md_cells(table):
    return [[c.md for c in row] for row in table.rows]


# ---- a tiny LaTeX scanner for the structural checks ------------------------------

def tex_rows(latex: str):
    """Split the tabular body (between \\toprule and \\bottomrule) into rows of cells,
    at '&' and '\\\\' outside braces; rule lines come back as ('rule', name)."""
    body = latex[latex.index(r"\toprule"):latex.index(r"\bottomrule") + len(r"\bottomrule")]
    items, cells, cell, depth, i = [], [], "", 0, 0
    while i < len(body):
        c = body[i]
        if c == "\\":
            nxt = body[i + 1]
            if nxt == "\\" and depth == 0:               # end of a row
                items.append(("row", cells + [cell.strip()]))
                cells, cell, i = [], "", i + 2
                continue
            if not nxt.isalpha():                         # \&, \{, \\ inside braces, ...
                cell, i = cell + body[i:i + 2], i + 2
                continue
            j = i + 1
            while j < len(body) and body[j].isalpha():
                j += 1
            name = body[i + 1:j]
            if name in ("toprule", "midrule", "bottomrule") and depth == 0:
                assert cell.strip() == "" and not cells, f"rule inside a row: {cell!r}"
                items.append(("rule", name))
                cell = ""
            else:
                cell += body[i:j]
            i = j
            continue
        if c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            assert depth >= 0, "unbalanced '}'"
        elif c == "&" and depth == 0:
            cells.append(cell.strip())
            cell, i = "", i + 1
            continue
        cell += c
        i += 1
    assert depth == 0 and cell.strip() == "", f"unterminated row {cell!r}"
    return items


def assert_balanced_braces(latex: str):
    depth = 0
    stripped = latex.replace("\\\\", "").replace(r"\{", "").replace(r"\}", "")
    for line in stripped.splitlines():
        if line.lstrip().startswith("%"):
            continue
        for c in line:
            depth += {"{": 1, "}": -1}.get(c, 0)
            assert depth >= 0, f"'}}' without '{{' in {line!r}"
    assert depth == 0


def assert_latex_structure(table, latex: str):
    assert_balanced_braces(latex)
    for env in ("table", "tabular"):
        assert latex.count(rf"\begin{{{env}}}") == latex.count(rf"\end{{{env}}}") == 1
    assert rf"\begin{{tabular}}{{{table.colspec}}}" in latex
    items = tex_rows(latex)
    n_cols = len(table.colspec.replace("|", ""))
    rows = [cells for kind, cells in items if kind == "row"]
    assert len(rows) == 1 + len(table.rows)                      # header + body
    assert all(len(cells) == n_cols for cells in rows), [len(c) for c in rows]
    assert all(cell.replace(r"\$", "").count("$") % 2 == 0 for row in rows for cell in row)
    # booktabs: \toprule, header, \midrule, body with its inner rules, \bottomrule
    kinds = [cells if kind == "rule" else "row" for kind, cells in items]
    expected = ["toprule", "row", "midrule"]
    for r in range(1, len(table.rows) + 1):
        expected.append("row")
        if r in table.rules_after:
            expected.append("midrule")
    assert kinds == expected + ["bottomrule"]
    assert r"\hline" not in latex
    return rows


def md_table_lines(markdown: str):
    return [line for line in markdown.splitlines() if line.startswith("|")]


def md_split(line: str):
    return [c.strip() for c in line.replace("\\|", "\0").strip("|").split("|")]


# ---- Table 1 ---------------------------------------------------------------------

def test_table1_rows_columns_and_marks():
    t = tables.table1()
    assert len(t.header) == 6 and len(t.rows) == 8
    assert [h.md for h in t.header] == ["NL G", "PO G", "Incremental stability",
                                        "K = K_Q ⇔ K stabilizes G", "Section", "References"]
    cells = md_cells(t)
    assert [row[:4] for row in cells] == TABLE1_MARKS
    assert [row[4] for row in cells] == TABLE1_SECTIONS
    assert [row[5] for row in cells] == TABLE1_REFERENCES
    tex = [[c.tex for c in row[:4]] for row in t.rows]
    assert tex == [[TEX_MARK[m] for m in row] for row in TABLE1_MARKS]


def test_table1_footnotes_match_the_marks_used():
    t = tables.table1()
    assert [(f.symbol, f.text.md) for f in t.footnotes] == TABLE1_FOOTNOTES
    assert t.footnotes[0].text.tex == r"Assumes $\mathcal{G}$ is stable."
    used = {c.md[3:].replace("\\", "") for row in t.rows for c in row[:4] if c.md.startswith("(")}
    assert used == {s for s, _ in TABLE1_FOOTNOTES}
    markdown = tables.render_markdown(t)
    for symbol, note in TABLE1_FOOTNOTES:
        assert f"- {tables.FOOTNOTE_SYMBOLS[symbol].md} {note}\n" in markdown
    latex = tables.render_latex(t)
    for f in t.footnotes:
        assert rf"\item[{tables.FOOTNOTE_SYMBOLS[f.symbol].tex}] {f.text.tex}" in latex
        assert rf"\tnote{{{tables.FOOTNOTE_SYMBOLS[f.symbol].tex}}}" in latex


def test_table1_rules_after_rows_3_and_7():
    t = tables.table1()
    assert t.rules_after == (3, 7)
    rows = assert_latex_structure(t, tables.render_latex(t))   # checks the rule positions
    assert rows[3][5] == r"Fujimoto \& Sugie 2000; Imura \& Yoshikawa 1997"
    assert "Horizontal rules after rows 3 and 7." in tables.render_markdown(t)
    # the paper's macros: \xmark is defined for a standalone \input
    assert tables.XMARK_DEFINITION in tables.render_latex(t)


# ---- Table 2 ---------------------------------------------------------------------

def table2_columns(table):
    return [list(col) for col in zip(*md_cells(table))]


def test_table2_printed_and_authors_values():
    t = tables.table2(tables.computed_gammas(), tables.computed_nus())
    assert len(t.header) == 5 and len(t.rows) == 5
    names, nu, gamma_paper, gamma_authors, computed = table2_columns(t)
    assert names == TABLE2_NAMES
    assert nu == TABLE2_NU
    assert gamma_paper == TABLE2_GAMMA_PAPER
    assert gamma_authors == TABLE2_GAMMA_AUTHORS
    assert "authors' code" in t.header[3].md and "computed by youla_ref" in t.header[4].md
    assert [t.rows[0][1].tex, t.rows[3][1].tex] == [r"$5\times 10^{-4}$", r"$10^{-2}$"]


def test_table2_shows_the_computed_nu_and_gamma_of_youla_ref(tmp_path):
    """With the real youla_ref.loopshaping the computed column shows "ν = ..., γ = ...":
    ν (1/D of the hard-coded filter) as the paper prints it, and γ within 1e-4 relative
    of the authors' values (the H-infinity recomputation agrees to 4 digits,
    docs/experiments.md;
    a relative error of the norm is the same in γ = 0.95 / norm)."""
    gammas, nus = tables.computed_gammas(), tables.computed_nus()
    assert gammas is not None and nus == {"yr": 5e-4, "lr": 5e-4, "nf": None, "fr": 1e-2}
    t = tables.table2(gammas, nus)
    assert t.header[4].md == "ν and γ, computed by youla_ref"
    computed = table2_columns(t)[4]
    for cell, nu_paper, gamma_authors in zip(computed[:4], TABLE2_NU, TABLE2_GAMMA_AUTHORS):
        nu_part, gamma_part = cell.split(", γ = ")
        assert nu_part == f"ν = {nu_paper}"
        assert abs(float(gamma_part) / float(gamma_authors) - 1) < 1e-4
    assert computed[4] == "–"
    assert [t.rows[0][4].tex, t.rows[3][4].tex] == [
        r"$\nu$ = $5\times 10^{-4}$, $\gamma$ = " + tables.format_gamma(gammas["yr"]),
        r"$\nu$ = $10^{-2}$, $\gamma$ = " + tables.format_gamma(gammas["fr"])]
    # end to end: the files show the computed numbers, nothing "not computed"
    run_paths = tables.run("quick", tmp_path)
    markdown = (tmp_path / "table2.md").read_text(encoding="utf-8")
    assert (f"| Youla-γREN | 5 × 10⁻⁴ | 1.7 | 1.68886 | ν = 5 × 10⁻⁴, "
            f"γ = {tables.format_gamma(gammas['yr'])} |") in markdown
    assert "| Residual-γREN | 10⁻² | 0.15 | 0.146474 | ν = 10⁻², γ = 0.14647" in markdown
    assert "| Youla-γREN (no filter) | – | 120 | 115.584 | ν = –, γ = 115.58" in markdown
    assert "not computed yet" not in markdown and "does not exist yet" not in markdown
    assert "table2_nus()" in markdown
    latex = (tmp_path / "table2.tex").read_text(encoding="utf-8")
    assert_latex_structure(t, latex)
    assert tables.format_gamma(gammas["yr"]) in latex             # the computed values too
    config = common.load_results(run_paths[0])["config"]
    assert config["gammas_computed"] is True and config["nus_computed"] is True


def test_format_nu():
    assert tables.format_nu(5e-4) == tables.Cell("5 × 10⁻⁴", r"$5\times 10^{-4}$")
    assert tables.format_nu(1e-2) == tables.Cell("10⁻²", r"$10^{-2}$")
    assert tables.format_nu(None) == tables.DASH
    assert tables.format_nu(2.5e3).md == "2.5 × 10³"


# ---- Table 3 ---------------------------------------------------------------------

def test_table3_rows():
    t = tables.table3()
    assert [h.md for h in t.header] == ["Policy", "Architecture", "Q", "Weight filter"]
    assert md_cells(t) == TABLE3
    assert t.footnotes == () and t.rules_after == ()


# ---- renderers -------------------------------------------------------------------

@pytest.mark.parametrize("number", tables.NUMBERS)
def test_latex_and_markdown_structure(number):
    t = tables.tables(tables.computed_gammas())[number - 1]
    latex = tables.render_latex(t)
    assert_latex_structure(t, latex)
    assert (r"\begin{threeparttable}" in latex) == bool(t.footnotes or t.notes)
    assert rf"\label{{{t.label}}}" in latex and rf"\caption{{{t.caption.tex}}}" in latex
    lines = md_table_lines(tables.render_markdown(t))
    assert len(lines) == 2 + len(t.rows)
    assert [len(md_split(line)) for line in lines] == [len(t.header)] * len(lines)
    assert md_split(lines[0]) == [h.md for h in t.header]


words = st.text(alphabet="abcXYZ019 &_%$#{}|-", min_size=0, max_size=8)


@settings(max_examples=examples(30))
@given(n_cols=st.integers(1, 5), n_rows=st.integers(2, 6), data=st.data())
def test_renderers_keep_the_grid_for_any_text(n_cols, n_rows, data):
    """Property: escaped text of any shape keeps one cell per column in both outputs."""
    header = tuple(tables.text(data.draw(words)) for _ in range(n_cols))
    rows = tuple(tuple(tables.text(data.draw(words)) for _ in range(n_cols))
                 for _ in range(n_rows))
    rules = tuple(sorted(data.draw(st.sets(st.integers(1, n_rows - 1), max_size=2))))
    t = tables.Table(9, "tab:x", tables.text("c"), "l" * n_cols, header, rows, rules)
    cells = assert_latex_structure(t, tables.render_latex(t))
    assert len(cells) == n_rows + 1
    lines = md_table_lines(tables.render_markdown(t))
    assert [len(md_split(line)) for line in lines] == [n_cols] * (n_rows + 2)


def test_marks_and_tables_reject_malformed_input():
    with pytest.raises(ValueError, match="check mark"):
        tables.mark("(✓)#")
    with pytest.raises(ValueError, match="columns"):
        tables.Table(9, "x", tables.text("c"), "ll", (tables.YES, tables.NO), ((tables.YES,),))


# ---- cache and runner ------------------------------------------------------------

def test_arrays_round_trip_through_npz(tmp_path):
    results = tables.compute("quick")
    assert all(v.dtype.kind in "UiS" for k, v in results.items() if k != "config")
    back = common.load_results(common.save_results(tmp_path / "t.npz", results))  # no pickle
    for t in tables.tables(tables.computed_gammas(), tables.computed_nus()):
        assert tables.table_from_arrays(back, t.number) == t


def test_run_writes_six_files_and_plot_only_rewrites_them(tmp_path):
    written = tables.run("quick", tmp_path)
    names = ["table1.md", "table1.tex", "table2.md", "table2.tex", "table3.md", "table3.tex"]
    assert [p.name for p in written] == ["tables.npz"] + names
    contents = {p.name: p.read_text(encoding="utf-8") for p in written[1:]}
    assert all(len(text) > 100 for text in contents.values())
    assert "not computed yet" not in contents["table2.md"]        # every gamma is computed
    for p in written[1:]:
        p.unlink()
    replot = tables.run("quick", tmp_path, plot_only=True)
    assert [p.name for p in replot] == names
    assert {p.name: p.read_text(encoding="utf-8") for p in replot} == contents
    with pytest.raises(FileNotFoundError, match="python -m paper_figures tables"):
        tables.run("quick", tmp_path, plot_only=True, cache=tmp_path / "empty")


def test_main_writes_into_out(tmp_path, capsys):
    tables.main(["--scale", "quick", "--out", str(tmp_path)])
    assert (tmp_path / "table3.tex").exists()
    assert "table1.md" in capsys.readouterr().out
