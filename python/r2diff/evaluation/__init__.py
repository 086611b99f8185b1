"""Evaluation on Meta-World: predicted motions executed open-loop, success rates per method, the suite."""
