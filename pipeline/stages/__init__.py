"""The stages after ingest. Each reads named arrays of a store and writes named arrays."""
