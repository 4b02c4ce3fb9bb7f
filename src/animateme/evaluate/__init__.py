"""animateme.evaluate"""
