"""The paper's section V-E metrics (`summary`), its tables (`tables`), report data (`report_data`)
and campaign aggregation with bootstrap intervals (`aggregate`)."""
