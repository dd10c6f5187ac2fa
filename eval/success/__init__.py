"""Success-rate evaluation of a Lift policy: trials, scenes, records, reports."""
