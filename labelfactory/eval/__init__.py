"""labelfactory.eval"""
