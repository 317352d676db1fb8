"""Everything viser: per-client sessions, the 3D view, the panels and the exports (the core never imports this)."""
