"""The operator's view (viser scene, panels, static pages); talks to the backend only."""
