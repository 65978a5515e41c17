"""Sessions as files: MCAP recording, replay, re-estimation, export and repair; CSV estimation."""
