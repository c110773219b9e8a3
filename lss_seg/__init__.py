"""lss_seg: see ../shared/DESIGN.md (built in a later issue)."""
