"""dogm_filter: see ../shared/DESIGN.md (built in a later issue)."""
