"""The randomly initialised network tests/test_evaluate.py evaluates (`--config` of
evaluate.py): the smoke config with conftest.MACHINERY's fields, plus the guided-upsampling
cue so the tool's guided output is exercised. The tool's plumbing does not depend on the
network, and this one compiles faster than the whole smoke network."""

from conftest import MACHINERY, smoke_config_with


def get_config():
    return smoke_config_with({**MACHINERY, "cond_dini_guided": True})
