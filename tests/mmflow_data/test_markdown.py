"""mmflow_data.markdown: the one table writer of every report."""

from mmflow_data.markdown import table, table_row


def test_a_table_is_its_header_rule_and_rows():
    assert table(["a", "b"], [[1, "x"], ["", 2.5]]) == ["| a | b |", "|---|---|", "| 1 | x |", "|  | 2.5 |"]


def test_alignment_per_column_and_no_rows():
    assert table(["p", "n", "m"], [], align=["left", "right"]) == ["| p | n | m |", "|---|---:|---|"]
    assert table_row(iter(["only"])) == "| only |"
