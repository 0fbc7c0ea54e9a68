"""The prompts file: text, JSON and CSV rows; seeds; folder names; errors naming the line."""

from __future__ import annotations

import pytest

from optimizer.batch.rows import BatchRow, read_prompt_rows, row_folder_names


def test_text_json_and_csv_rows(tmp_path):
    text = tmp_path / "p.txt"
    text.write_text("a zombie\n\n# a comment\n  a ghost  \n")
    assert read_prompt_rows(text) == [BatchRow("a zombie", 0), BatchRow("a ghost", 0)]
    assert [(r.prompt, r.seed) for r in read_prompt_rows(text, seeds=2)] == [
        ("a zombie", 0),
        ("a zombie", 1),
        ("a ghost", 0),
        ("a ghost", 1),
    ]
    assert {r.seed for r in read_prompt_rows(text, seed=7)} == {7}
    js = tmp_path / "p.json"
    js.write_text(
        '["a witch", {"prompt": "a vampire", "seed": 3, "set": {"optim.texture_lr": 0.01}},'
        ' {"prompt": "an elf", "set": ["run.log_every=5"]}]'
    )
    assert read_prompt_rows(js, seeds=1) == [
        BatchRow("a witch", 0),
        BatchRow("a vampire", 3, ("optim.texture_lr=0.01",)),
        BatchRow("an elf", 0, ("run.log_every=5",)),
    ]
    csv = tmp_path / "p.csv"
    csv.write_text(
        'prompt,seed,optim.texture_lr,segment.kind\n"a zombie, green",2,0.02,\na ghost,,,background\n'
    )
    assert read_prompt_rows(csv) == [
        BatchRow("a zombie, green", 2, ("optim.texture_lr=0.02",)),
        BatchRow("a ghost", 0, ('segment.kind="background"',)),
    ]


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("p.txt", "# only comments\n", "no prompts"),
        ("p.json", '{"prompt": "x"}', "expected a JSON list of rows"),
        ("p.json", '[{"prompt": "x", "sed": 1}]', "row 1: unknown keys ['sed']"),
        ("p.json", '[{"prompt": "x", "seed": "one"}]', "row 1: seed 'one' is not an integer"),
        (
            "p.json",
            '[{"prompt": "x", "set": {"lr": 1}}]',
            "row 1: setting 'lr' must be section.key",
        ),
        ("p.csv", "text\nx\n", "needs a 'prompt' column"),
        ("p.csv", "prompt,seed\nx,-1\n", "line 2: seed '-1' must be a whole number >= 0"),
        ("p.txt", "a zombie\na zombie\n", "the same row twice"),
    ],
)
def test_malformed_files_name_the_file_and_line(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        read_prompt_rows(path)


def test_one_folder_per_row_even_when_slugs_collide():
    rows = [
        BatchRow("a zombie", 0),
        BatchRow("A Zombie!", 0),
        BatchRow("a zombie", 1),
        BatchRow("a ghost", 0),
    ]
    names = row_folder_names(rows)
    assert names[2:] == ["a_zombie-1", "a_ghost-0"]
    assert len(set(names)) == 4 and all(n.startswith("a_zombie-0-") for n in names[:2])
