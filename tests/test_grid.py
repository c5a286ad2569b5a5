import numpy as np
import pytest

from cap_companion.core.grid import (
    GridSpec,
    candidate_bins,
    candidate_cells,
    cell_center_m,
    cell_of,
    heading_bin,
    in_grid,
)
from swarm_shared.geo import GeoOrigin, ardupilot_north_east_m

GRID = GridSpec()


def test_heading_bins_follow_the_compass():
    assert heading_bin(np.array([0.0, 22.4, 22.6, 90.0, 180.0, 270.0, 337.6, 359.0])).tolist() == [
        0, 0, 1, 2, 4, 6, 0, 0]


def test_candidates_are_heading_minus_two_to_plus_two():
    assert candidate_bins(np.array([0])).tolist() == [[6, 7, 0, 1, 2]]
    assert candidate_bins(np.array([5])).tolist() == [[3, 4, 5, 6, 7]]


def test_candidate_cells_from_heading_north_hop_one():
    cells, valid = candidate_cells(np.array([[30, 30]]), np.array([0]), 1, GRID)
    assert cells[0].tolist() == [[29, 30], [29, 31], [30, 31], [31, 31], [31, 30]]
    assert valid.all()


def test_candidates_hop_four_diagonal_are_hop_cells_on_both_axes():
    cells, _ = candidate_cells(np.array([[10, 10]]), np.array([1]), 4, GRID)
    assert cells[0, 2].tolist() == [14, 14]


def test_cells_outside_the_map_are_invalid():
    _, valid = candidate_cells(np.array([[59, 59]]), np.array([1]), 1, GRID)
    assert not valid.any()
    _, valid = candidate_cells(np.array([[0, 30]]), np.array([0]), 1, GRID)
    assert valid.tolist() == [[False, False, True, True, True]]


def test_cell_of_and_centre_round_trip():
    pos = np.array([[0.0, 0.0], [99.99, 150.0], [5999.0, 5999.0], [-1.0, 10.0]])
    cells = cell_of(pos, GRID)
    assert cells.tolist() == [[0, 0], [0, 1], [59, 59], [-1, 0]]
    assert in_grid(cells, GRID).tolist() == [True, True, True, False]
    assert cell_center_m(np.array([[0, 0], [59, 59]]), GRID).tolist() == [[50, 50], [5950, 5950]]


def test_geo_round_trip_is_centimetre_accurate():
    origin = GeoOrigin(lat_deg=-35.363261, lon_deg=149.165230, alt_amsl_m=584.0)
    pos = np.array([[0.0, 0.0], [6000.0, 6000.0], [1234.5, -321.0]])
    lat, lon = origin.to_lat_lon_deg(pos)
    assert np.allclose(origin.to_enu_m(lat, lon), pos, atol=0.01)
    # One degree of latitude is about 111 km there.
    assert 110_000 < 6000.0 / (lat[1] - origin.lat_deg) < 112_000


def test_ardupilots_flat_earth_is_a_sphere_a_third_of_a_percent_off_wgs84_at_cmac():
    # ArduPilot's LOCATION_SCALING_FACTOR: 0.011131884502145034 m per 1e-7 degree.
    north, east = ardupilot_north_east_m(-35.0 + 1e-7, 149.0, -35.0, 149.0)
    assert north == pytest.approx(0.011131884502145034, rel=1e-6) and east == 0.0
    # East: scaled by the cosine of the mean latitude, across the antimeridian too.
    north, east = ardupilot_north_east_m(-35.0, -179.99, -35.0, 179.99)
    assert east == pytest.approx(0.02 * 111318.84502145034 * np.cos(np.radians(35.0)))
    # 1 km north of CMAC on WGS-84 is 3.3 m further on ArduPilot's sphere.
    origin = GeoOrigin(lat_deg=-35.363261, lon_deg=149.165230)
    lat, lon = origin.to_lat_lon_deg(np.array([0.0, 1000.0]))
    north, east = ardupilot_north_east_m(lat, lon, origin.lat_deg, origin.lon_deg)
    assert north - 1000.0 == pytest.approx(3.3, abs=0.1) and abs(east) < 1e-6


def test_bad_grid_is_rejected():
    with pytest.raises(ValueError, match="cell_size_m"):
        GridSpec(cell_size_m=0)
