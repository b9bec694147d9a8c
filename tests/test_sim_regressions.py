"""Worlds that once broke the simulator."""
from superfusion.datasets.sim.simulate import _scene_seed
from superfusion.datasets.sim.world import generate_world


def test_world_without_white_paint_generates():
    # scene 10 of seed 100: single-lane roads, no crossings or stop lines -> no white paint
    world = generate_world(_scene_seed(100, 10), drive_length=305.0)
    assert all(len(quads) for quads, _ in world.paint)
