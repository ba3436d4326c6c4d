"""labelfactory.store"""
