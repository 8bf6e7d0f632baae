"""The eight ReMemBench tasks, grouped by the kind of memory they need."""
