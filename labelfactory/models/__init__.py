"""labelfactory.models"""
