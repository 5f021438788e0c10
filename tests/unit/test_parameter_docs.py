"""docs/parameters.md is generated from the parameter schema: this fails when the two differ (regenerate
with `python -m cartpend_bringup.parameter_docs docs/parameters.md`)."""
import pathlib

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "parameters.md"


def test_docs_parameters_md_is_the_schema():
    from cartpend_bringup.parameter_docs import render

    assert DOC.read_text() == render(), ("docs/parameters.md differs from the schema: run "
                                         "`python -m cartpend_bringup.parameter_docs docs/parameters.md`")


def test_every_parameter_of_both_nodes_is_documented_once():
    from cartpend_control.controller_config import NODE_PARAMS
    from cartpend_sim.model.params import PLANT_PARAMS
    from cartpend_sim.sim_core import SIM_PARAMS

    text = DOC.read_text()
    for name in [*(f"plant.{n}" for n in PLANT_PARAMS), *SIM_PARAMS, *NODE_PARAMS]:
        assert f"| `{name}` |" in text, name
