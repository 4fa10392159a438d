"""Planning: potential fields, fuzzy fusion, and the path-generation MPC planners."""
