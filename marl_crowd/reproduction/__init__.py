"""The paper's evaluation, reproduced: the grid of cells, running them, the report (scripts/reproduce.py)."""
