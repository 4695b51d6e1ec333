"""The model zoo and the Pareto front of fitbrdf.compare (fits and timings: test_cli_verbs.py)."""
from fitbrdf.compare import material_spec, pareto_front, zoo_specs
from fitbrdf.models import LOBES, parse_terms


def test_the_zoo_holds_every_registered_lobe_with_one_diffuse_term():
    specs = zoo_specs()
    assert len(specs) == len(LOBES)
    for name, spec in zip(LOBES, specs):
        classes = [t.cls for t in parse_terms(spec)]
        assert classes[0] is LOBES[name]
        assert sum(cls.diffuse for cls in classes) == 1, spec
        assert isinstance(LOBES[name].diffuse, bool)
    assert material_spec("GGX") == "ggx+lambert" and material_spec("principled") == "disney"
    assert material_spec("diffuse") == "lambert" and material_spec("oren-nayar") == "oren-nayar"


def test_pareto_front_keeps_the_points_nothing_beats_in_cost_order():
    costs = [3.0, 1.0, 2.0, 2.0, 1.0]
    errors = [0.1, 0.5, 0.2, 0.3, 0.5]
    # (2, 0.3) is beaten by (2, 0.2); the two equal points (1, 0.5) do not beat each other.
    assert pareto_front(costs, errors) == [1, 4, 2, 0]
    assert pareto_front([1.0], [0.0]) == [0]
