"""Readings of runs already made: the return at a step, a long curve's course, a BNN posterior's learning."""
