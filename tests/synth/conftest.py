import pytest

import synth


@pytest.fixture(scope="session")
def small_clip() -> synth.Clip:
    """A rendered clip with movers, no photometric changes, small enough to be quick."""
    return synth.generate_clip(1_000_000_010, num_frames=16, image_size=(192, 144),
                               num_tracks=600, difficulty="many_movers", trajectory="sideways",
                               photometric=False, dynamic_query_fraction=0.3)
