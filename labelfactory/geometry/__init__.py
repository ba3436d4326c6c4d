"""labelfactory.geometry"""
