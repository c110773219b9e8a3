"""pipeline (top floor): stages/ (one module per stage), labels/ (boxes and grids -> inputs and
targets), sample_store (the sample store's writer and verifier), executor (a stage's scenes, local
or on Ray), orchestrate (``dogmflow run``), demo, online/, view/, and cli/ (the command line).
docs/design.md "Floors" maps which module owns which contract."""
