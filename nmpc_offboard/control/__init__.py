"""Controllers: the interface every controller implements, the NMPC of Problem 1 and its
transcription, the lower level (17)-(18), the output modes, and the baselines. Numerics only."""
