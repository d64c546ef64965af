"""Groups of jobs that differ only in their seed, and their statistics over seeds."""
