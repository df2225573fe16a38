//! Operators that bring data into a graph: simulated sensors, live devices, recordings.
