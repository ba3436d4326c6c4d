"""labelfactory.report"""
