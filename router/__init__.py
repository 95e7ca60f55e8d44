"""PATCH-Router (paper Sec. 3.3): intervention signals + robot availability → one decision
per arm. Imports the contracts only (DESIGN.md); built by the router issue."""
