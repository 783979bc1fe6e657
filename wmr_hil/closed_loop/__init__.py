"""In-process closed-loop simulation of the method: scenario files, the loop, its report."""
