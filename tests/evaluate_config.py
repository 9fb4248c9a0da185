"""The randomly initialised network tests/test_evaluate.py evaluates (`--config` of
evaluate.py): the smoke config with conftest.MACHINERY's fields, plus the guided-upsampling
cue so the tool's guided output is exercised. The tool's plumbing does not depend on the
network; this one compiles in about half the smoke network's time."""

from configs import smoke
from conftest import MACHINERY


def get_config():
    c = smoke.get_config()
    for k, v in {**MACHINERY, "cond_dini_guided": True}.items():
        c.model[k] = v
    return c
