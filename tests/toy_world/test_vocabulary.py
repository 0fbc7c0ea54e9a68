"""A prompt for the world's models with words they do not know is named in one warning line."""

from optimizer.cli import warn_outside_world
from optimizer.train.config import build_config


def test_words_outside_the_world_are_named_and_real_models_get_no_check(capsys):
    line = warn_outside_world(build_config("a zombie, Batman wearing a hat", "toy"))
    assert line is not None and "'zombie', 'batman'" in line and "'hat'" not in line
    assert "blue" in line.split("the world's words:")[1]  # the vocabulary is listed
    assert capsys.readouterr().err.strip() == line  # one line, on stderr
    assert warn_outside_world(build_config("a bald blue person wearing a hat", "toy")) is None
    # a model that is not the world's (the paper's hub id): no check
    assert warn_outside_world(build_config("a zombie", "paper")) is None
    assert capsys.readouterr().err == ""
