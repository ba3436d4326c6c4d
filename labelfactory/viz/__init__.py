"""labelfactory.viz"""
