"""What a run leaves behind and shows: the MCAP recording, its replay, the live Foxglove view."""
