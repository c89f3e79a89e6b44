"""The executive process (see node.py)."""
