"""Experiment drivers on top of esac_mjx: resumable sweeps to JSONL, markdown tables and learning
curves, and the paper's Table 1 (main_table) and Table 4 (capacity) grids."""
