"""IoU / AP per distance interval, planning success, report tables."""
