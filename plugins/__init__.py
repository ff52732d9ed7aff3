"""facerig's built-in region model plugins, registered through entry points like any third party's."""
