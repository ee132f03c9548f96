pub mod headless;
pub mod sim;
