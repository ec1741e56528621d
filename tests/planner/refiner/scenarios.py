"""Plain scenario builders for the refiner's tests."""

from planner import Scenario, load_scenario


def rest_to_rest(*points, **scenario) -> Scenario:
    """A 2-D (or 3-D) double-integrator scenario of agents from and to rest: rest_to_rest((start, goal), ...),
    dt = 1, T = 10, u_max = 0.2, required distances 0.15 between agents and 0.1 + radius to obstacles, unless
    given in `scenario`."""
    dim = len(points[0][0])
    agents = [{"start": [*p, *[0.0] * dim], "goal": [*q, *[0.0] * dim]} for p, q in points]
    base = {"dynamics": {"model": "double_integrator", "dim": dim}, "dt": 1.0, "horizon": 10, "u_max": 0.2,
            "agent_radius": 0.05, "clearance": 0.05}
    return load_scenario({**base, **scenario, "agents": agents})
