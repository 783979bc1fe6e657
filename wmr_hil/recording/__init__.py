"""Recordings of a robot's topics: MCAP files that Foxglove Studio opens and replay reads losslessly."""
