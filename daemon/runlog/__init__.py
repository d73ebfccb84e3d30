"""The MCAP run log: the tick's hand-off, the writer process, schemas, reading back."""
