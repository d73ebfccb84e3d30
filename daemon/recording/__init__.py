"""Demonstration recordings: the record loop, the trial files, learning from them."""
